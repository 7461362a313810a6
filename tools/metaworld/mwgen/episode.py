"""One expert episode: seeded reset, scripted expert, stored frames and labels."""

from __future__ import annotations

from dataclasses import dataclass

import metaworld
import mujoco
import numpy as np
from metaworld.policies import ENV_POLICY_MAP

from episodes.shards import EpisodeConfig  # noqa: F401  (how an episode is run and stored)

from .render import Camera, FrameRenderer, downsample, gripper_box, gripper_geoms
from .tasks import PHASE_INDEX, PHASES, TaskSpec

MAX_BOXES = 2  # room for two hands (the egocentric domain); robot frames use one


@dataclass
class Episode:
    task: str
    seed: int
    instruction_index: int
    success: bool
    first_success_step: int  # -1 when never successful
    env_steps: int
    rgb_128: np.ndarray  # (n, 128, 128, 3) uint8
    rgb_64: np.ndarray  # (n, 64, 64, 3) uint8
    boxes: np.ndarray  # (n, MAX_BOXES, 4) f32, normalized xyxy, zero rows unused
    box_count: np.ndarray  # (n,) uint8
    ee_xyz: np.ndarray  # (n, 3) f32, env.tcp_center
    gripper: np.ndarray  # (n,) f32, obs[3]: normalized finger separation
    action: np.ndarray  # (n, 4) f32, the expert action taken from this frame
    phase: np.ndarray  # (n,) uint8, index into tasks.PHASES
    env_step: np.ndarray  # (n,) int32
    narrations: list[str]

    @property
    def n_frames(self) -> int:
        return int(self.rgb_64.shape[0])


class TaskRunner:
    """Holds one task's environment, expert and renderer; runs seeded episodes.

    The environment is built once. Each episode starts from `mj_resetData`, so
    nothing carries over from the previous one, and its object and goal
    positions come from `env.np_random` seeded with the episode seed: the same
    seed gives the same episode, whatever ran before it.
    """

    def __init__(self, spec: TaskSpec):
        self.spec = spec
        self.env = metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[spec.env_name](seed=0)
        self.policy = ENV_POLICY_MAP[spec.policy_name]()
        self.frames = FrameRenderer(self.env.model)
        self.camera = Camera.of(self.env.model)
        self.geoms = gripper_geoms(self.env.model)

    def reset(self, seed: int) -> np.ndarray:
        env = self.env
        mujoco.mj_resetData(env.model, env.data)
        env.seed(seed)
        env.seeded_rand_vec = True
        env._freeze_rand_vec = False
        obs, _ = env.reset()
        return obs

    def box(self) -> np.ndarray | None:
        return gripper_box(self.env.model, self.env.data, self.camera, self.geoms)

    def run(self, seed: int, cfg: EpisodeConfig) -> Episode:
        env, spec = self.env, self.spec
        if cfg.post_success_frames < 1 or not 1 <= cfg.max_env_steps <= env.max_path_length:
            raise ValueError(f"post_success_frames must be >= 1 and max_env_steps in 1..{env.max_path_length}")
        obs = self.reset(seed)
        n_instr = len(spec.instructions)
        rows: dict[str, list] = {k: [] for k in ("rgb", "box", "ee", "grip", "act", "phase", "step")}
        first_success = -1
        done_frames = 0
        step = 0
        while True:
            # The phase is read before the expert acts: some experts (door-open)
            # edit their parsed observation in place, which is a view of `obs`.
            store = step % cfg.frame_skip == 0
            if store:
                done_phase = first_success >= 0
                phase = "done" if done_phase else spec.phase_of(self.policy._parse_obs(obs.copy()))
            action = np.clip(self.policy.get_action(obs.copy()), -1.0, 1.0).astype(np.float32)
            if store:
                rows["rgb"].append(self.frames.rgb(env.data))
                rows["box"].append(self.box())
                rows["ee"].append(np.asarray(env.tcp_center, dtype=np.float32))
                rows["grip"].append(np.float32(obs[3]))
                rows["act"].append(action)
                rows["phase"].append(PHASE_INDEX[phase])
                rows["step"].append(step)
                done_frames += done_phase
                if done_phase and done_frames >= cfg.post_success_frames:
                    break
            if step >= cfg.max_env_steps:
                break
            obs, _, _, _, info = env.step(action)
            step += 1
            if first_success < 0 and info.get("success", 0.0) > 0.5:
                first_success = step

        n = len(rows["rgb"])
        rgb128 = np.stack(rows["rgb"])
        boxes = np.zeros((n, MAX_BOXES, 4), np.float32)
        count = np.zeros((n,), np.uint8)
        for i, b in enumerate(rows["box"]):
            if b is not None:
                boxes[i, 0] = b
                count[i] = 1
        phase = np.array(rows["phase"], np.uint8)
        return Episode(
            task=spec.name,
            seed=seed,
            instruction_index=seed % n_instr,
            success=first_success >= 0,
            first_success_step=first_success,
            env_steps=step,
            rgb_128=rgb128,
            rgb_64=np.stack([downsample(x) for x in rgb128]),
            boxes=boxes,
            box_count=count,
            ee_xyz=np.stack(rows["ee"]).astype(np.float32),
            gripper=np.array(rows["grip"], np.float32),
            action=np.stack(rows["act"]).astype(np.float32),
            phase=phase,
            env_step=np.array(rows["step"], np.int32),
            narrations=[spec.narrations[PHASES[p]] for p in phase],
        )

    def close(self) -> None:
        self.frames.close()
        self.env.close()
