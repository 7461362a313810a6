"""The closed-loop harness: the controller, the episode's agreement with the
dataset, and a two-episode smoke of the whole command (CI)."""

import json
from pathlib import Path

import numpy as np
import pytest

import tools.closedloop  # noqa: F401  (mwgen on the path)
from mwgen.episode import TaskRunner
from mwgen.render import downsample
from mwgen.tasks import TASK_BY_NAME
from safetensors.numpy import load_file

from tools.closedloop import __main__ as cli
from tools.closedloop.control import Gains
from tools.closedloop.episode import observe, run
from tools.closedloop.policies import ConstantVelocity

ROOT = Path(__file__).resolve().parents[3]


def test_controller_is_proportional_and_clipped():
    g = Gains(kp=10.0, grip_close=0.85)
    tcp = np.array([0.0, 0.6, 0.2])
    a = g.action(np.array([0.01, 0.6, 0.15, 1.0]), tcp)
    np.testing.assert_allclose(a, [0.1, 0.0, -0.5, -1.0], atol=1e-6)
    assert Gains().kp == 25.0  # the gain chosen on val
    a = g.action(np.array([1.0, -1.0, 0.2, 0.5]), tcp)
    np.testing.assert_allclose(a, [1.0, -1.0, 0.0, 1.0], atol=1e-6)  # clipped as the expert's; closing


def test_the_loop_sees_what_the_dataset_stored():
    """The first state of a closed-loop episode is the dataset's first frame of
    the same seed (assets/episodes: test seeds 200000, 200001), box and state."""
    sh = load_file(ROOT / "assets/episodes/test/drawer-open-000.safetensors")
    runner = TaskRunner(TASK_BY_NAME["drawer-open"])
    try:
        obs = runner.reset(200000)
        s = observe(runner, obs, 0)
        assert np.array_equal(downsample(s.rgb128), sh["rgb_64"][0])
        np.testing.assert_allclose(s.box, sh["boxes"][0, 0], atol=1e-6)
        np.testing.assert_allclose(s.ee, sh["ee_xyz"][0], atol=1e-6)
        assert abs(s.grip - sh["gripper"][0]) < 1e-6
    finally:
        runner.close()


def test_expert_succeeds_and_constant_velocity_stays():
    runner = TaskRunner(TASK_BY_NAME["reach"])
    try:
        expert = run(runner, 100000, None, Gains())
        assert expert["success"] and expert["predictions"] == 0
        still = run(runner, 100000, ConstantVelocity(), Gains())
        assert not still["success"] and still["steps"] == 500  # from rest it never moves
    finally:
        runner.close()


def test_two_episode_smoke(tmp_path):
    """The command end to end: the shipped student on two val episodes, the
    table, the strips, and a rerun that resumes instead of running again."""
    args = ["--policy", "student", "--split", "val", "--episodes", "1", "--tasks", "reach,drawer-open",
            "--workers", "1", "--strips", "--out", str(tmp_path)]
    assert cli.main(args) == 0
    rows = [json.loads(x) for x in (tmp_path / "student-state-val.jsonl").read_text().splitlines()]
    assert sorted(r["task"] for r in rows) == ["drawer-open", "reach"]
    for r in rows:
        assert r["predictions"] == (r["steps"] + 7) // 8  # one prediction a state
        assert r["prompt"] == TASK_BY_NAME[r["task"]].instructions[r["seed"] % len(TASK_BY_NAME[r["task"]].instructions)]
    md = (tmp_path / "student-state-val.md").read_text()
    assert "| reach | 1 |" in md and "**all**" in md
    assert (tmp_path / "student-state-val.png").stat().st_size > 10_000
    assert cli.main(args) == 0  # resumed: nothing run twice
    assert len((tmp_path / "student-state-val.jsonl").read_text().splitlines()) == 2


# --- the ego-hand tasks (tools/closedloop/egohand.py) ---------------------------------------------


class _Stay:
    """A policy that keeps the wrist where it is and remembers what it saw."""

    name = "stay"

    def reset(self, task, task_index, prompt):
        self.prompt, self.seen = prompt, []

    def predict(self, prev, cur):
        from tools.closedloop.policies import Prediction

        self.seen.append(cur)
        return Prediction(np.r_[cur.ee, cur.grip], cur.box)


def test_the_hand_loop_sees_what_the_dataset_stored():
    """The first state of an ego-hand closed-loop episode is the dataset's first frame of the same
    seed (assets/episodes-egohand: the first test episode of drawer-place, two hands), its boxes,
    wrist and grasp state, and its prompt the episode's instruction."""
    from tools.closedloop.egohand import HandEpisode

    from safetensors import safe_open

    path = ROOT / "assets/episodes-egohand/test/drawer-place-000.safetensors"
    sh = load_file(path)
    with safe_open(str(path), "np") as f:
        ep = json.loads(f.metadata()["egopm"])["episodes"][0]
    assert ep["seed"] == 200000
    stay = _Stay()
    r = HandEpisode("drawer-place").run(200000, stay, Gains())
    s = stay.seen[0]
    assert np.array_equal(downsample(s.rgb128), sh["rgb_64"][0])
    np.testing.assert_allclose(s.box, sh["boxes"][0, 0], atol=1e-6)
    assert len(s.others) == 1
    np.testing.assert_allclose(s.others[0], sh["boxes"][0, 1], atol=1e-6)  # the left hand
    np.testing.assert_allclose(s.ee, sh["ee_xyz"][0], atol=1e-6)
    assert abs(s.grip - sh["gripper"][0]) < 1e-6
    assert r["prompt"] == ep["instruction"]
    assert not r["success"] and r["grasps_taken"] == 0  # a wrist that stays grasps nothing


def test_the_hand_expert_and_the_tracked_expert_succeed():
    """The script succeeds by itself and through the controller and the grasp rule (its grasp taken
    where the hand reached the object); constant velocity from rest never moves the wrist."""
    from tools.closedloop.egohand import HandEpisode, TrackScript
    from tools.closedloop.policies import ConstantVelocity

    h = HandEpisode("pick-place")
    expert = h.run(100000, None, Gains())
    assert expert["success"] and expert["predictions"] == 0
    tracked = h.run(100000, TrackScript(), Gains())
    assert tracked["success"] and tracked["grasps_taken"] == 1 and not tracked["grasp_pending"]
    still = h.run(100000, ConstantVelocity(), Gains())
    assert not still["success"] and still["grasps_taken"] == 0  # the script grasped and let go of air


def test_hand_smoke(tmp_path):
    """The command on the ego-hand domain: the shipped student on one val episode, its table and strip."""
    args = ["--domain", "ego-hand", "--policy", "student", "--split", "val", "--episodes", "1", "--tasks", "reach-touch",
            "--workers", "1", "--strips", "--out", str(tmp_path)]
    assert cli.main(args) == 0
    rows = [json.loads(x) for x in (tmp_path / "ego-hand-student-state-val.jsonl").read_text().splitlines()]
    assert [r["task"] for r in rows] == ["reach-touch"]
    assert rows[0]["predictions"] == (rows[0]["steps"] + 7) // 8
    assert "| reach-touch | 1 |" in (tmp_path / "ego-hand-student-state-val.md").read_text()
    assert (tmp_path / "ego-hand-student-state-val.png").stat().st_size > 10_000


def test_strips_draw_a_box_with_swapped_corners(tmp_path):
    """A predicted box whose corners come swapped (the blind model's may) is drawn, not an error."""
    from tools.closedloop.episode import Trace
    from tools.closedloop.strips import draw

    tr = Trace(steps=[0, 8], frames=[np.zeros((128, 128, 3), np.uint8)] * 2, boxes=[np.array([0.1, 0.1, 0.3, 0.3])] * 2,
               others=[[np.array([0.5, 0.5, 0.7, 0.7])]] * 2, predicted=[None, np.array([0.4, 0.6, 0.2, 0.3])],
               narrations=["", "the hand reaches"])
    r = {"task": "reach-touch", "seed": 1, "prompt": "touch it", "success": False, "steps": 16, "success_step": -1}
    draw({("reach-touch", 1): (r, tr)}, ["reach-touch"], tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 1000
