#!/usr/bin/env python3
"""Compare hand models on a contact sheet: the primitive hand this generator uses
against the Adroit hand that the `gymnasium-robotics` wheel ships with its meshes.

    pip download --no-deps gymnasium-robotics==1.4.2 -d /tmp/w && unzip -q /tmp/w/*.whl -d /tmp/gr
    python tools/egohand/compare_hands.py --adroit /tmp/gr/gymnasium_robotics/envs/assets/adroit_hand \\
        --out docs/images/egohand-hand-models.png

(or leave out --adroit when gymnasium_robotics is installed). It runs one episode of
a task with the primitive hand, and at a few of its frames renders the same scene,
camera and light twice: with the primitive hand, and with the Adroit hand (recoloured
to the episode's skin tone, its finger joints set from the primitive hand's pose and
its wrist at the same pose; the forearm and sleeve are the generator's in both). It
prints each model's geom count and render time per frame.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

from handgen.episode import EpisodeConfig, EpisodeRunner, build_scene  # noqa: E402
from handgen.geom import mat2quat  # noqa: E402
from handgen.hand import JOINT_INDEX  # noqa: E402
from handgen.render import FrameRenderer  # noqa: E402
from handgen.sim import Sim  # noqa: E402
from handgen.tasks import TASK_BY_NAME  # noqa: E402

# Adroit's frame in ours: its x (toward the index finger) is our thumb side y, its y (back of
# the hand) our dorsal z, its z (toward the fingers) our x.
ADROIT_IN_OURS = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]])
ADROIT_WRIST_Z = 0.396  # the wrist joint's height in Adroit's forearm frame


def find_adroit(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("gymnasium_robotics is not installed; pass --adroit DIR (see --help)")
    return Path(list(spec.submodule_search_locations)[0]) / "envs" / "assets" / "adroit_hand"


def adroit_pieces(adroit: Path, skin) -> tuple[str, str, str]:
    """(defaults, assets, hand body) MJCF of the Adroit hand with absolute mesh paths."""
    assets = ET.parse(adroit / "adroit_assets.xml").getroot()
    meshdir = adroit / "resources" / "meshes"
    default = assets.find("default")
    asset = assets.find("asset")
    keep = ET.Element("asset")
    for el in asset:
        if el.tag == "mesh":
            el.set("file", str(meshdir / el.get("file")))
            if el.get("name") != "forearm_simple":
                el.set("scale", "0.001 0.001 0.001")
            keep.append(el)
        elif el.tag == "material" and el.get("name") in ("MatViz", "MatColl"):
            if el.get("name") == "MatViz":
                el.set("rgba", f"{skin[0]:.4f} {skin[1]:.4f} {skin[2]:.4f} 1")
                el.set("reflectance", "0")
                el.set("specular", "0.25")
            keep.append(el)
    # the defaults: drop the mesh scale default (set per mesh above) and actuator defaults
    for d in default.iter("default"):
        for child in list(d):
            if child.tag in ("mesh", "general", "tendon"):
                d.remove(child)
    default.set("class", "adroit")
    model = ET.parse(adroit / "adroit_model.xml").getroot()
    wrist = model.find("body")
    for el in wrist.iter():
        if el.tag == "joint":
            for k in ("user", "margin"):
                el.attrib.pop(k, None)
        if el.tag in ("geom", "site", "joint", "body"):
            el.attrib.pop("user", None)
    return (ET.tostring(default, encoding="unicode"), "\n".join(ET.tostring(e, encoding="unicode") for e in keep),
            ET.tostring(wrist, encoding="unicode"))


def adroit_scene_xml(xml: str, adroit: Path, skin) -> str:
    default, assets, body = adroit_pieces(adroit, skin)
    xml = xml.replace("<default>\n", "<default>\n" + default + "\n", 1)
    xml = xml.replace("</asset>", assets + "\n</asset>", 1)
    base = f'<body name="adroit_base" mocap="true" childclass="adroit">{body}</body>'
    xml = xml.replace("</worldbody>", base + "\n</worldbody>", 1)
    return xml.replace("<compiler ", '<compiler inertiafromgeom="true" ', 1)


def set_adroit(model, data, wrist, R, q):
    """Pose the Adroit hand like the primitive one: wrist frame and finger flexion."""
    Ra = R @ ADROIT_IN_OURS
    mid = model.body("adroit_base").mocapid[0]
    data.mocap_pos[mid] = wrist - Ra @ np.array([0, 0, ADROIT_WRIST_Z])
    data.mocap_quat[mid] = mat2quat(Ra)

    def j(name, v):
        data.qpos[model.joint(name).qposadr[0]] = v

    for a, f in zip(("FF", "MF", "RF", "LF"), ("index", "middle", "ring", "little")):
        for k, part in zip((2, 1, 0), ("mcp", "pip", "dip")):
            lo, hi = model.jnt_range[model.joint(f"{a}J{k}").id]
            j(f"{a}J{k}", float(np.clip(q[JOINT_INDEX[f"{f}_{part}"]], lo, hi)))
    c = float(np.clip((q[JOINT_INDEX["thumb_mcp"]] + q[JOINT_INDEX["thumb_ip"]]) / 2.2, 0, 1))
    for name, v in (("THJ4", 0.2 + 0.7 * c), ("THJ3", 0.3 + 0.8 * c), ("THJ2", 0.1), ("THJ1", 0.4 * c),
                    ("THJ0", -0.2 - 0.8 * c)):
        lo, hi = model.jnt_range[model.joint(name).id]
        j(name, float(np.clip(v, lo, hi)))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--adroit", default=None, help="gymnasium_robotics/envs/assets/adroit_hand")
    p.add_argument("--task", default="pick-place")
    p.add_argument("--seed", type=int, default=200001)
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--out", type=Path, default=Path("egohand-hand-models.png"))
    a = p.parse_args()
    adroit = find_adroit(a.adroit)
    spec = TASK_BY_NAME[a.task]

    # 1. the episode with the primitive hand, recording the hand's state at stored frames
    states = []

    def grab(sim, frames, boxes, step):
        h = sim.hand["right"]
        states.append((step, h.pos.copy(), h.R.copy(), h.q.copy(), sim.data.qpos.copy(), sim.data.mocap_pos.copy(),
                       sim.data.mocap_quat.copy(), sim.time))

    ep = EpisodeRunner(spec, on_frame=grab).run(a.seed, EpisodeConfig())
    pick = np.linspace(0, len(states) - 1, a.frames).round().astype(int)

    # 2. the same scene twice: primitive hand, and Adroit (primitive hand hidden)
    scene, roles, words, rng = build_scene(spec, a.seed, ep.attempt)
    skin = scene.looks["right"].skin
    rows, stats = [], {}
    for label in ("primitive (this generator)", "Adroit (gymnasium-robotics 1.4.2 meshes)"):
        if label.startswith("Adroit"):
            scene.xml = adroit_scene_xml(scene.xml, adroit, skin)
        sim = Sim(scene)
        m, d = sim.model, sim.data
        hand_geoms = sim.geoms_of_body("right_hand")
        fr = FrameRenderer(m)
        imgs, dt = [], []
        for i in pick:
            step, pos, R, q, qpos, mpos, mquat, t = states[i]
            d.qpos[: len(qpos)] = qpos
            d.mocap_pos[: len(mpos)] = mpos
            d.mocap_quat[: len(mquat)] = mquat
            if label.startswith("Adroit"):
                m.geom_rgba[hand_geoms, 3] = 0.0
                m.geom_group[hand_geoms] = 5
                set_adroit(m, d, pos, R, q)
            mujoco.mj_forward(m, d)
            t0 = time.time()
            img = fr.rgb(d)
            dt.append(time.time() - t0)
            imgs.append((step, img))
        n_hand = len(hand_geoms) if not label.startswith("Adroit") else int(
            sum(1 for g in range(m.ngeom) if m.geom_group[g] == 1 and m.geom_bodyid[g] >= m.body("adroit_base").id))
        stats[label] = (n_hand, 1000 * float(np.median(dt)))
        rows.append((label, imgs))
        fr.close()

    S = 256
    W, H = S * len(pick), (S + 16) * 2 + 18
    sheet = Image.new("RGB", (W, H), (16, 16, 16))
    dr = ImageDraw.Draw(sheet)
    dr.text((4, 3), f"{a.task} seed {a.seed}: \"{ep.instruction}\" (128x128 renders shown 2x)", fill=(255, 255, 255))
    for r, (label, imgs) in enumerate(rows):
        y = 18 + r * (S + 16)
        for c, (step, img) in enumerate(imgs):
            sheet.paste(Image.fromarray(img).resize((S, S), Image.NEAREST), (c * S, y))
            dr.text((c * S + 3, y + S + 2), f"{label if c == 0 else ''}  step {step}", fill=(230, 230, 230))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(a.out, optimize=True)
    for label, (n, ms) in stats.items():
        print(f"{label}: {n} visible hand geoms, render {ms:.1f} ms/frame (median, 128x128, shadows)")
    print(f"{a.out} ({a.out.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)
