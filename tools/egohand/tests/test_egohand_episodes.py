"""Episodes: boxes against segmentation, scripted success, determinism, labels."""

import hashlib
import string

import numpy as np
import pytest

from handgen.boxcheck import Collector
from handgen.episode import EpisodeConfig, EpisodeRunner
from handgen.render import downsample
from handgen.shards import shard_bytes
from handgen.tasks import PHASES, TASK_BY_NAME, TASKS, side_wrap

TASK_NAMES = [t.name for t in TASKS]


@pytest.mark.parametrize("task", TASK_NAMES)
def test_boxes_hold_the_hands_segmentation(task):
    """Every stored frame: >= 90% of each hand's segmented pixels inside its box, and the box
    not absurdly larger than what is seen."""
    col = Collector(every=1)
    ep = EpisodeRunner(TASK_BY_NAME[task], on_frame=col).run(200_001, EpisodeConfig())
    hands = TASK_BY_NAME[task].hands
    for side in hands:
        rows = [r for r in col.rows if r[0] == side]
        assert len(rows) >= 0.8 * ep.n_frames, f"{task}: {side} hand seen in {len(rows)}/{ep.n_frames} frames"
        for _, share, ratio, step, tight, alone in rows:
            assert share >= 0.9, f"{task} {side} step {step}: {share:.3f} of the hand's pixels in its box"
            # against the hand's whole silhouette (occluders hidden), as the gripper test's 6x
            assert alone <= 6, f"{task} {side} step {step}: box {alone:.1f}x the hand's pixels"
            assert tight <= 1.6, f"{task} {side} step {step}: box {tight:.2f}x the tight box of the hand's pixels"


@pytest.mark.parametrize("task", TASK_NAMES)
def test_scripts_succeed_by_simulator_state(task):
    r = EpisodeRunner(TASK_BY_NAME[task], render=False)
    for seed in (200_002, 200_003, 200_004):
        ep = r.run(seed, EpisodeConfig())
        assert ep.success, f"{task} seed {seed} failed (last phase {PHASES[ep.phase[-1]]})"
        assert ep.first_success_step > 0


def test_same_seed_same_bytes_whatever_ran_before():
    cfg = EpisodeConfig()
    r = EpisodeRunner(TASK_BY_NAME["push"])
    a = shard_bytes("test", "push", [r.run(200_003, cfg)])
    r.run(200_004, cfg)  # something else in between
    b = shard_bytes("test", "push", [r.run(200_003, cfg)])
    c = shard_bytes("test", "push", [EpisodeRunner(TASK_BY_NAME["push"]).run(200_003, cfg)])
    assert hashlib.sha256(a).digest() == hashlib.sha256(b).digest() == hashlib.sha256(c).digest()
    d = shard_bytes("test", "push", [r.run(200_004, cfg)])
    assert a != d, "different seeds must give different episodes"


def test_episode_labels_are_consistent():
    spec = TASK_BY_NAME["pick-place"]
    ep = EpisodeRunner(spec).run(200_000, EpisodeConfig(post_success_frames=3))
    n = ep.n_frames
    assert ep.success and ep.first_success_step > 0
    assert ep.rgb_128.shape == (n, 128, 128, 3) and ep.rgb_64.shape == (n, 64, 64, 3)
    assert np.array_equal(ep.rgb_64, np.stack([downsample(x) for x in ep.rgb_128]))
    assert list(ep.env_step) == list(range(0, 4 * n, 4))
    names = [PHASES[p] for p in ep.phase]
    assert names[-3:] == ["done"] * 3 and names.count("done") == 3
    # phases come in the task's order
    order = [spec.phases.index(x) for x in names]
    assert order == sorted(order) and names[0] == "reach" and {"grasp", "lift", "carry"} <= set(names)
    for p, s in zip(names, ep.narrations):
        assert s == spec.narrations[p].format(**ep.words)
    assert ep.instruction == spec.instructions[ep.instruction_index].format(**ep.words)
    assert ep.words["obj"] in ep.instruction
    assert (ep.box_count == 1).all() and (ep.boxes[:, 1] == 0).all()
    b = ep.boxes[:, 0]
    assert ((b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])).all() and (b >= 0).all() and (b <= 1).all()
    assert np.abs(np.diff(b, axis=0)).sum() > 0.05  # the hand moves
    # grasp state: open at the start, closed while carrying, open again at the end
    g = ep.gripper
    carry = np.array([x == "carry" for x in names])
    assert g[0] < 0.3 and g[carry].min() > g[0] + 0.2 and g[-1] < g[carry].min()
    assert ((ep.action >= -1) & (ep.action <= 1)).all()
    # the wrist travels at least 15 cm
    assert np.linalg.norm(ep.ee_xyz[0] - ep.ee_xyz[names.index("grasp")]) > 0.12


def test_two_handed_slots():
    """drawer-place: slot 0 is the right hand, slot 1 the left, in every frame."""
    ep = EpisodeRunner(TASK_BY_NAME["drawer-place"]).run(200_000, EpisodeConfig())
    assert ep.hands == ("right", "left")
    assert (ep.box_count == 2).all()
    cx = (ep.boxes[:, :, 0] + ep.boxes[:, :, 2]) / 2
    assert np.mean(cx[:, 1] < cx[:, 0]) > 0.8, "the left hand's box is mostly left of the right hand's"
    names = [PHASES[p] for p in ep.phase]
    assert names[0] == "left_reach" and "left_pull" in names and "release" in names


def test_grasp_closes_onto_the_surface():
    """The fingers stop at the object's surface: none inside it, several touching."""
    r = EpisodeRunner(TASK_BY_NAME["pick-place"], render=False)
    scene, sim, ctx, words = r.setup(200_005, 0)
    pre, at, closed = side_wrap(ctx, "right", "obj", -0.3)
    ctx.plan.sync()
    ctx.plan.put("right", closed)
    col = ctx.col("obj")
    d = [ctx.plan.dist(g, col) for g in ctx.plan.digit_geoms["right"]]
    assert min(d) > -0.001, d
    assert sum(x < 0.006 for x in d) >= 3, d
    ctx.plan.put("right", pre)
    assert ctx.plan.dist(ctx.plan.all_geoms["right"], col) > 0.01


def test_every_task_has_phases_narrations_and_paraphrases():
    assert TASK_NAMES == ["reach-touch", "pick-place", "push", "drawer-open", "drawer-close", "pour", "stack",
                          "drawer-place"]
    assert any(len(t.hands) == 2 for t in TASKS)
    for t in TASKS:
        assert len(t.instructions) >= 4 and len(set(t.instructions)) == len(t.instructions)
        assert t.phases[-1] == "done" and set(t.narrations) == set(t.phases)
        for s in list(t.instructions) + list(t.narrations.values()):
            fields = {f for _, f, _, _ in string.Formatter().parse(s) if f}
            assert fields <= {"obj", "target", "drawer"}, s
            hand_words = [w for w in ("right", "left") if w in s]
            if s in t.narrations.values():
                assert hand_words, f"a narration names the hand: {s!r}"


def test_downsample_is_2x2_mean_rounded_half_up():
    x = np.zeros((128, 128, 3), np.uint8)
    x[0, 0], x[0, 1], x[1, 0], x[1, 1] = 1, 2, 2, 1  # mean 1.5 -> 2
    x[2:4, 2:4] = 255
    y = downsample(x)
    assert y.shape == (64, 64, 3) and y[0, 0, 0] == 2 and y[1, 1, 0] == 255 and y[0, 1, 0] == 0
