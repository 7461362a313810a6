"""Episodes: projection against segmentation, determinism, labels."""

import hashlib

import numpy as np
import pytest

from check_boxes import coverage
from mwgen.episode import EpisodeConfig, TaskRunner
from mwgen.render import downsample
from mwgen.shards import shard_bytes
from mwgen.tasks import PHASES, TASK_BY_NAME, TASKS


@pytest.fixture(scope="module")
def runners():
    rs = {}
    yield lambda name: rs.setdefault(name, TaskRunner(TASK_BY_NAME[name]))
    for r in rs.values():
        r.close()


@pytest.mark.parametrize("task", [t.name for t in TASKS])
def test_box_holds_the_gripper_segmentation(runners, task):
    """The projected box holds >= 90% of the gripper's segmentation pixels."""
    r = runners(task)
    obs = r.reset(200_001)
    checked = 0
    for step in range(120):
        if step % 15 == 0:
            c = coverage(r)
            if c is not None:
                share, area_ratio = c
                assert share >= 0.9, f"{task} step {step}: {share:.2f} of pixels in box"
                # and the box is not absurdly larger than what is seen
                assert area_ratio <= 6, f"{task} step {step}: box area {area_ratio:.1f}x the gripper pixels"
                checked += 1
        obs, *_ = r.env.step(np.clip(r.policy.get_action(obs), -1, 1))
    assert checked >= 6


def test_same_seed_same_bytes_whatever_ran_before(runners):
    cfg = EpisodeConfig()
    r = runners("push")
    a = shard_bytes("test", "push", [r.run(200_003, cfg)])
    r.run(200_004, cfg)  # something else in between
    b = shard_bytes("test", "push", [r.run(200_003, cfg)])
    fresh = TaskRunner(TASK_BY_NAME["push"])
    c = shard_bytes("test", "push", [fresh.run(200_003, cfg)])
    fresh.close()
    assert hashlib.sha256(a).digest() == hashlib.sha256(b).digest() == hashlib.sha256(c).digest()
    d = shard_bytes("test", "push", [r.run(200_004, cfg)])
    assert a != d, "different seeds must give different episodes"


def test_episode_labels_are_consistent(runners):
    spec = TASK_BY_NAME["pick-place"]
    ep = runners("pick-place").run(200_000, EpisodeConfig(post_success_frames=3))
    n = ep.n_frames
    assert ep.success and ep.first_success_step > 0
    assert ep.rgb_128.shape == (n, 128, 128, 3) and ep.rgb_64.shape == (n, 64, 64, 3)
    assert np.array_equal(ep.rgb_64, np.stack([downsample(x) for x in ep.rgb_128]))
    assert list(ep.env_step) == list(range(0, 4 * n, 4))
    names = [PHASES[p] for p in ep.phase]
    assert names[-3:] == ["done"] * 3 and names.count("done") == 3
    assert set(names) <= set(spec.phases)
    assert names[0] == "reach_above" and "carry" in names
    assert ep.narrations[0] == spec.narrations["reach_above"]
    assert (ep.box_count == 1).all()
    b = ep.boxes[:, 0]
    assert ((b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])).all() and (b >= 0).all() and (b <= 1).all()
    assert (ep.boxes[:, 1] == 0).all()
    # the gripper moves: boxes are not all the same
    assert np.abs(np.diff(b, axis=0)).sum() > 0.05


def test_downsample_is_2x2_mean_rounded_half_up():
    x = np.zeros((128, 128, 3), np.uint8)
    x[0, 0], x[0, 1], x[1, 0], x[1, 1] = 1, 2, 2, 1  # mean 1.5 -> 2
    x[2:4, 2:4] = 255
    y = downsample(x)
    assert y.shape == (64, 64, 3) and y[0, 0, 0] == 2 and y[1, 1, 0] == 255 and y[0, 1, 0] == 0


def test_every_task_has_a_phase_reader_and_paraphrases():
    assert [t.name for t in TASKS] == [
        "reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close",
        "button-press-topdown", "peg-insert-side", "window-open", "window-close",
    ]
    for t in TASKS:
        assert len(t.instructions) >= 3 and len(set(t.instructions)) == len(t.instructions)
        assert t.phases[-1] == "done"
