"""BVH reader, forward kinematics, Y-up -> Z-up, and the limb mapper (core.synthetic.bvh)."""

from pathlib import Path

import numpy as np
import pytest

from core.synthetic import bvh
from core.synthetic.body import J, JOINTS, SCORED
from core.errors import InputError
from core.synthetic.captures import bvh_motion

DATA = Path(__file__).parent / "data"
CLIPS = sorted(DATA.glob("cmu_131_0*.bvh"))

# Root with 6 channels in a non-default order, a chest (X Y Z order) and an arm (Y X Z order).
TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 2 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    JOINT Arm
    {
      OFFSET 1 0 0
      CHANNELS 3 Yrotation Xrotation Zrotation
      End Site
      {
        OFFSET 0 0 1
      }
    }
  }
}
MOTION
Frames: 4
Frame Time: 0.5
1 2 3 0 0 0  0 0 0  0 0 0
10 0 0 90 0 0  0 90 0  0 0 0
0 0 0 0 0 0  90 90 0  0 0 0
0 0 0 0 0 0  0 0 0  90 90 0
"""


def test_tiny_fk_matches_hand_computed_positions():
    b = bvh.parse_bvh(TINY, "tiny.bvh")
    assert b.names == ["Hips", "Chest", "Arm", "Arm_end"]
    assert list(b.parents) == [-1, 0, 1, 2]
    assert b.is_end.tolist() == [False, False, False, True]
    assert b.frame_count == 4 and b.fps == pytest.approx(2.0)
    pos, rot = bvh.forward_kinematics(b)
    expected = np.array([
        # identity: offsets added to the root position
        [[1, 2, 3], [1, 4, 3], [2, 4, 3], [2, 4, 4]],
        # root turned 90 deg about Z, chest 90 deg about Y: (1,0,0) -> Rz Ry -> (0,0,-1)
        [[10, 0, 0], [8, 0, 0], [8, 0, -1], [8, 1, -1]],
        # chest X=90 then Y=90 in listed order: Rx @ Ry (1,0,0) = (0,1,0), not (0,0,-1)
        [[0, 0, 0], [0, 2, 0], [0, 3, 0], [1, 3, 0]],
        # arm Y=90, X=90 (order Y X Z): Ry @ Rx (0,0,1) = (0,-1,0), not (1,0,0)
        [[0, 0, 0], [0, 2, 0], [1, 2, 0], [1, 1, 0]],
    ], dtype=float)
    np.testing.assert_allclose(pos, expected, atol=1e-9)
    # rotations are proper
    np.testing.assert_allclose(np.linalg.det(rot[:, :3]), 1.0, atol=1e-9)


def test_position_channels_on_a_child_replace_its_offset():
    text = TINY.replace("CHANNELS 3 Xrotation Yrotation Zrotation",
                        "CHANNELS 4 Yposition Xrotation Yrotation Zrotation")
    rows = ["1 2 3 0 0 0 5 0 0 0 0 0 0", "10 0 0 90 0 0 5 0 90 0 0 0 0",
            "0 0 0 0 0 0 5 90 90 0 0 0 0", "0 0 0 0 0 0 5 0 0 0 90 90 0"]
    text = text.split("Frame Time: 0.5")[0] + "Frame Time: 0.5\n" + "\n".join(rows) + "\n"
    b = bvh.parse_bvh(text, "pos.bvh")
    pos, _ = bvh.forward_kinematics(b, frames=[0, 1])
    np.testing.assert_allclose(pos[0, 1], [1, 7, 3], atol=1e-9)  # y 5 instead of offset 2
    np.testing.assert_allclose(pos[1, 1], [5, 0, 0], atol=1e-9)  # (0,5,0) turned by Rz(90)


def test_y_up_to_z_up():
    np.testing.assert_allclose(bvh.y_up_to_z_up([1.0, 2.0, 3.0]), [1.0, -3.0, 2.0])
    pts = np.random.default_rng(0).normal(size=(5, 4, 3))
    z = bvh.y_up_to_z_up(pts)
    # a proper rotation: lengths and handedness kept
    np.testing.assert_allclose(np.linalg.norm(z, axis=-1), np.linalg.norm(pts, axis=-1))
    R = bvh.y_up_to_z_up(np.eye(3)).T
    assert np.linalg.det(R) == pytest.approx(1.0)
    # BVH up (+Y) becomes +Z; BVH forward (+Z) becomes -Y; left (+X) stays +X
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, -1, 0], atol=1e-12)


def _common_bvh(prefix="", knee="LeftLeg", toes=True):
    """A small skeleton in the common naming (LeftShoulder = clavicle), 3 frames."""

    def leg(side, sx):
        toe = (f"""JOINT {prefix}{side}ToeBase
        {{ OFFSET 0 -6 12 CHANNELS 3 Zrotation Xrotation Yrotation
          End Site {{ OFFSET 0 0 6 }}
        }}""" if toes else "End Site { OFFSET 0 -6 12 }")
        return f"""
  JOINT {prefix}{side}UpLeg
  {{ OFFSET {sx * 10} -5 0 CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT {prefix}{knee.replace('Left', side)}
    {{ OFFSET 0 -42 0 CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT {prefix}{side}Foot
      {{ OFFSET 0 -42 0 CHANNELS 3 Zrotation Xrotation Yrotation
        {toe}
      }}
    }}
  }}"""

    def arm(side, sx):
        return f"""
        JOINT {prefix}{side}Shoulder
        {{ OFFSET {sx * 4} 8 0 CHANNELS 3 Zrotation Xrotation Yrotation
          JOINT {prefix}{side}Arm
          {{ OFFSET {sx * 12} 0 0 CHANNELS 3 Zrotation Xrotation Yrotation
            JOINT {prefix}{side}ForeArm
            {{ OFFSET {sx * 28} 0 0 CHANNELS 3 Zrotation Xrotation Yrotation
              JOINT {prefix}{side}Hand
              {{ OFFSET {sx * 24} 0 0 CHANNELS 3 Zrotation Xrotation Yrotation
                End Site {{ OFFSET {sx * 18} 0 0 }}
              }}
            }}
          }}
        }}"""
    text = f"""HIERARCHY
ROOT {prefix}Hips
{{ OFFSET 0 0 0 CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
{leg('Left', 1)}{leg('Right', -1)}
  JOINT {prefix}Spine
  {{ OFFSET 0 12 0 CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT {prefix}Spine1
    {{ OFFSET 0 10 0 CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT {prefix}Spine2
      {{ OFFSET 0 10 0 CHANNELS 3 Zrotation Xrotation Yrotation
        JOINT {prefix}Neck
        {{ OFFSET 0 14 0 CHANNELS 3 Zrotation Xrotation Yrotation
          JOINT {prefix}Head
          {{ OFFSET 0 8 0 CHANNELS 3 Zrotation Xrotation Yrotation
            End Site {{ OFFSET 0 20 0 }}
          }}
        }}{arm('Left', 1)}{arm('Right', -1)}
      }}
    }}
  }}
}}
MOTION
Frames: 3
Frame Time: 0.0333333
"""
    n = 6 + 3 * (21 if toes else 19)
    rows = []
    for f in range(3):
        v = np.zeros(n)
        v[1] = 100.0
        v[2] = 10.0 * f
        rows.append(" ".join(f"{x:g}" for x in v))
    return text + "\n".join(rows) + "\n"


@pytest.mark.parametrize("prefix", ["", "mixamorig:"])
def test_common_naming_maps(tmp_path, prefix):
    path = tmp_path / "common.bvh"
    path.write_text(_common_bvh(prefix))
    b = bvh.read_bvh(path)
    m = bvh.map_limbs(b)
    got = {k: b.names[v] for k, v in m.index.items()}
    expect = {"hips": "Hips", "spine": "Spine", "chest": "Spine2", "neck": "Neck",
              "head": "Head", "head_end": "Head_end", "thigh.L": "LeftUpLeg",
              "shin.L": "LeftLeg", "foot.L": "LeftFoot", "toe.L": "LeftToeBase",
              "toe.L_end": "LeftToeBase_end", "shoulder.L": "LeftShoulder",
              "upper_arm.L": "LeftArm", "forearm.L": "LeftForeArm", "hand.L": "LeftHand",
              "hand.L_end": "LeftHand_end", "upper_arm.R": "RightArm", "shin.R": "RightLeg"}
    for k, v in expect.items():
        assert got[k] == prefix + v, k
    # mapped into Z-up metres at the requested height, standing on the floor
    mo = bvh_motion(path, height=1.6, stride=1)
    assert mo.positions.shape == (3, len(JOINTS), 3) and mo.fps == pytest.approx(30.0)
    p = mo.positions[0]
    assert p[J["head_end"], 2] == pytest.approx(1.6, rel=0.01)  # straight legs in the rest
    assert p[J["hand.L"], 0] > 0.5 and p[J["hand.R"], 0] < -0.5  # T-pose, left at +X
    assert p[J["toe.L"], 1] < p[J["foot.L"], 1]  # feet point forward, to -Y
    # BVH root moving +Z (forward) moves the body to -Y; mean root XY centred
    assert mo.positions[2, J["hips"], 1] < mo.positions[0, J["hips"], 1]
    np.testing.assert_allclose(mo.positions[:, J["hips"], :2].mean(axis=0), 0.0, atol=1e-9)


def test_feet_without_toe_joints(tmp_path):
    path = tmp_path / "notoes.bvh"
    path.write_text(_common_bvh(toes=False))
    b = bvh.read_bvh(path)
    m = bvh.map_limbs(b)
    assert b.names[m.index["toe.L"]] == "LeftFoot_end" and "toe.L_end" in m.extend
    p = m.positions(bvh.rest_positions(b))
    # the toe tip continues the foot past the ball by 40 % of the ankle-ball offset
    np.testing.assert_allclose(p[J["toe.L_end"]] - p[J["toe.L"]],
                               0.4 * (p[J["toe.L"]] - p[J["foot.L"]]), atol=1e-12)


def test_unmappable_skeleton_fails_clearly(tmp_path):
    path = tmp_path / "robot.bvh"
    path.write_text(_common_bvh(knee="LeftSegmentB"))
    with pytest.raises(InputError) as e:
        bvh.map_limbs(bvh.read_bvh(path))
    msg = str(e.value)
    assert "robot.bvh" in msg and "left knee" in msg and "\n" not in msg
    with pytest.raises(InputError, match="robot.bvh"):
        bvh_motion(path)


@pytest.mark.parametrize("clip", CLIPS, ids=lambda p: p.name)
def test_shared_clips_map_and_have_the_requested_height(clip):
    b = bvh.read_bvh(clip)
    m = bvh.map_limbs(b)
    got = {k: b.names[v] for k, v in m.index.items()}
    assert got["thigh.L"] == "LeftHip" and got["shin.L"] == "LeftKnee"
    assert got["foot.R"] == "RightAnkle" and got["toe.R"] == "RightToe"
    assert got["upper_arm.L"] == "LeftShoulder" and got["forearm.L"] == "LeftElbow"
    assert got["hand.R"] == "RightWrist" and got["hand.R_end"] == "RFingers_end"
    assert got["spine"] == "Chest" and got["neck"] == "Neck" and got["head"] == "Head"
    assert got["head_end"] == "Head_end"
    mo = bvh_motion(clip, height=1.75, count=40)
    assert len(mo) == 40 and mo.fps == 30.0
    head = mo.positions[:, J["head_end"], 2]
    # the clips start standing: head top near H (posture and floor estimate within 5 %)
    assert np.median(head[:10]) == pytest.approx(1.75, rel=0.05)
    # feet on the floor, head up
    assert mo.positions[..., 2].min() > -0.03
    assert np.all(head > mo.positions[:, J["hips"], 2])
    # handedness kept: (left - right) x forward points down, as +X x -Y = -Z
    lat = mo.positions[:, J["thigh.L"]] - mo.positions[:, J["thigh.R"]]
    fwd = mo.positions[:, J["toe.L"]] - mo.positions[:, J["foot.L"]]
    assert np.median(np.cross(np.c_[lat[:, :2], np.zeros(len(lat))],
                              np.c_[fwd[:, :2], np.zeros(len(fwd))])[:, 2]) < 0
    # bone lengths scale with H
    mo2 = bvh_motion(clip, height=1.5, count=5)
    ratio = mo2.positions[0, J["shin.L"]] - mo2.positions[0, J["foot.L"]]
    full = mo.positions[0, J["shin.L"]] - mo.positions[0, J["foot.L"]]
    assert np.linalg.norm(ratio) / np.linalg.norm(full) == pytest.approx(1.5 / 1.75, rel=1e-6)
    assert len(SCORED) == 22


@pytest.mark.parametrize("text, problem", [
    ("", "not a BVH file"),
    ("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0\n", "unexpected end of file"),
    (TINY.replace("Yrotation Xrotation Zrotation", "Yrotation Wrotation Zrotation"),
     "unknown channel 'Wrotation'"),
    (TINY.replace("OFFSET 1 0 0", "OFFSET 1 zero 0"), "expected a number"),
    (TINY.replace("Frames: 4", "Frames: 5"), "fewer than 5 frames"),
    (TINY.replace("MOTION", "MOTIONS"), "expected MOTION"),
    (TINY.replace("10 0 0 90", "10 0 0 x9"), "non-numeric value 'x9'"),
])
def test_malformed_files_fail_with_one_line(tmp_path, text, problem):
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    with pytest.raises(InputError) as e:
        bvh.read_bvh(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and problem in msg and "\n" not in msg


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        bvh.read_bvh(tmp_path / "nope.bvh")


def test_side_patterns():
    assert bvh.side_of("LeftShoulder") == "L" and bvh.side_of("mixamorig:RightArm") == "R"
    assert bvh.side_of("lhand") == "L" and bvh.side_of("RThumb") == "R"
    assert bvh.side_of("LHipJoint") == "L" and bvh.side_of("upperarm_l") == "L"
    assert bvh.side_of("lowerback") is None and bvh.side_of("Hips") is None
