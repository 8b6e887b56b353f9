"""The result JSON contract: round trip, atomic writes, and validation messages."""

import json

import numpy as np
import pytest

from core.errors import InputError
from core.formats.result import KinematicResult, read_result, write_result


def small_result():
    positions = np.random.default_rng(0).normal(size=(3, 4, 3))
    return KinematicResult(frames=[5, 6, 7], joint_names=["hips", "spine", "head", "head_end"],
                           parents=[-1, 0, 1, 2], positions=positions,
                           intervals=[{"start": 5, "end": 7, "coherent": True}],
                           parameters={"topology": "human"},
                           extras={"rest_frame": 6, "coherent": [True, True, True]})


def test_round_trip_keeps_every_field(tmp_path):
    result = small_result()
    write_result(result, tmp_path / "out.json")
    back = read_result(tmp_path / "out.json")
    assert back.frames == [5, 6, 7]
    assert back.joint_names == result.joint_names and back.parents == result.parents
    np.testing.assert_allclose(back.positions, result.positions, atol=1e-6)
    assert back.intervals == result.intervals
    assert back.extras["rest_frame"] == 6
    np.testing.assert_allclose(back.rest_positions(), result.positions[1], atol=1e-6)
    data = json.loads((tmp_path / "out.json").read_text())
    assert data["format"] == "reebrig-kinematics" and data["version"] == 1
    assert data["joints"][1] == {"name": "spine", "parent": "hips"}
    assert list(tmp_path.iterdir()) == [tmp_path / "out.json"]


def test_bones_run_from_each_joint_to_its_first_child():
    result = KinematicResult(frames=[1], joint_names=["hips", "spine", "thigh.L", "thigh.L_end"],
                             parents=[-1, 0, 0, 2], positions=np.zeros((1, 4, 3)))
    assert result.bones() == [(0, 1), (2, 3)]


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(format="other"), "'format' is 'other'"),
    (lambda d: d.pop("positions"), "missing 'positions'"),
    (lambda d: d["joints"][2].update(parent="nobody"), "unknown parent 'nobody'"),
    (lambda d: d["positions"].pop(), r"positions have shape \(2, 4, 3\)"),
    (lambda d: d["joints"][0].update(parent="spine"), "exactly one root"),
    (lambda d: d.update(frames=[1, 1, 2]), "frame number appears twice"),
    (lambda d: d["intervals"][0].pop("coherent"), "'coherent'"),
])
def test_malformed_files_name_the_problem(tmp_path, mutate, message):
    data = small_result().to_dict()
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=message) as info:
        read_result(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_failed_write_leaves_no_file(tmp_path):
    result = small_result()
    result.extras["bad"] = object()
    with pytest.raises(TypeError):
        write_result(result, tmp_path / "out.json")
    assert list(tmp_path.iterdir()) == []
