"""The primitive hand: its structure, the mirrored left hand, grasps that stop at the surface."""

import mujoco
import numpy as np
import pytest

from handgen.hand import DIGITS, JOINTS, SHAPES, HandLook, hand_assets_xml, hand_body_xml, pose_vector


def hand_model(sides=("right", "left")):
    look = HandLook()
    xml = f"""<mujoco><compiler angle="radian"/>
    <default><default class="hand"><geom contype="0" conaffinity="0" group="1"/></default></default>
    <asset>{''.join(hand_assets_xml(s, look) for s in sides)}</asset>
    <worldbody>{''.join(hand_body_xml(s, look) for s in sides)}</worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    return m, mujoco.MjData(m)


def test_five_digits_twenty_joints_per_hand():
    m, d = hand_model()
    for side in ("right", "left"):
        for j in JOINTS:
            assert m.joint(f"{side}_{j}").type == mujoco.mjtJoint.mjJNT_HINGE
        for dg in DIGITS:
            # three bones per digit
            for k in (1, 2, 3):
                assert m.body(f"{side}_{dg}_{k}").id > 0
    assert len(JOINTS) == 20


def test_left_hand_mirrors_the_right():
    """Same pose vector -> the left hand's geoms are the right hand's reflected in the xz plane."""
    m, d = hand_model()
    rng = np.random.default_rng(0)
    for shape in SHAPES:
        q = pose_vector(shape, rng.uniform(0, 1, 5))
        for side in ("right", "left"):
            d.qpos[[m.joint(f"{side}_{j}").qposadr[0] for j in JOINTS]] = q
        mujoco.mj_kinematics(m, d)
        for dg in DIGITS:
            pr = d.xpos[m.body(f"right_{dg}_3").id]
            pl = d.xpos[m.body(f"left_{dg}_3").id]
            np.testing.assert_allclose(pl, pr * [1, -1, 1], atol=1e-9)


def test_thumb_opposes_in_a_pinch():
    """Closing the pinch brings the thumb tip to the index tip (a human thumb, not a sixth finger)."""
    m, d = hand_model(("right",))

    def tips(c):
        d.qpos[[m.joint(f"right_{j}").qposadr[0] for j in JOINTS]] = pose_vector("pinch", c)
        mujoco.mj_kinematics(m, d)
        th = d.xpos[m.body("right_thumb_3").id] + d.xmat[m.body("right_thumb_3").id].reshape(3, 3) @ [0.027, 0, 0]
        ix = d.xpos[m.body("right_index_3").id] + d.xmat[m.body("right_index_3").id].reshape(3, 3) @ [0.021, 0, 0]
        return th, ix

    th0, ix0 = tips(0.0)
    th1, ix1 = tips(1.0)
    assert np.linalg.norm(th0 - ix0) > 0.05
    assert np.linalg.norm(th1 - ix1) < 0.02
    # the thumb lies on the radial (+y) side at rest, under the palm (-z) when opposed
    assert th0[1] > 0.04 and th1[2] < -0.03


@pytest.mark.parametrize("shape", list(SHAPES))
def test_shapes_are_within_human_ranges(shape):
    for c in (0.0, 1.0):
        q = pose_vector(shape, c)
        assert np.all(np.abs(q) <= 1.7), shape
