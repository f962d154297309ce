"""The camera's one record (to_dict / from_dict / == / hash) and the camera-VCR split."""

from __future__ import annotations

import copy
import json
import math
import pickle
from pathlib import Path

import pytest
import torch

import exdof
from exdof import DualFisheye, KannalaBrandt, LensModelError, ShapeError, random_rotation
from exdof.data.store import camera_from_meta, camera_meta
from exdof.geometry import VCR

ROOT = Path(__file__).resolve().parents[2]
MEASURED_T_L = (math.radians(0.67), math.radians(1.11), math.radians(178.76))


def _cameras() -> list[DualFisheye]:
    kb = KannalaBrandt(0.01, -0.002, 0.0, 0.0, theta_limit=math.radians(120))
    return [
        DualFisheye(64),
        DualFisheye(32, fov=math.radians(120)),
        DualFisheye(48, fov=math.radians(200), lens="equisolid"),
        DualFisheye(40, fov=math.radians(190), lens=kb, T_l=MEASURED_T_L),
        DualFisheye(16, lens="stereographic", T_l=torch.eye(4, dtype=torch.float64)),
    ]


@pytest.mark.parametrize("cam", _cameras(), ids=repr)
def test_round_trip_is_exact_through_json(cam):
    d = cam.to_dict()
    back = DualFisheye.from_dict(json.loads(json.dumps(d)))
    assert back == cam and hash(back) == hash(cam)
    assert back.to_dict() == d
    assert torch.equal(back.T_l, cam.T_l) and torch.equal(back.R_body_from_optical, cam.R_body_from_optical)
    assert back.lens == cam.lens and back.fov == cam.fov and back.size == cam.size


def test_record_is_todays_dataset_entry():
    """to_dict writes the entry dataset.json and model configs have always held."""
    assert DualFisheye(64).to_dict() == {
        "size": 64,
        "fov": math.pi,
        "lens": "equidistant",
        "T_l": [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]],
    }
    kb = DualFisheye(8, lens=KannalaBrandt(0.1, theta_limit=2.0), fov=3.0).to_dict()
    assert kb["lens_params"] == {"k1": 0.1, "k2": 0.0, "k3": 0.0, "k4": 0.0, "theta_limit": 2.0}
    cam = _cameras()[3]
    assert camera_meta(cam) == cam.to_dict() and camera_from_meta(cam.to_dict()) == cam


def test_records_on_disk_still_load():
    """The shipped weights' and the cpu results' model configs name their camera as it was recorded."""
    files = sorted((ROOT / "src/exdof/assets/pretrained").glob("*/*/model.json"))
    files += sorted((ROOT / "results/cpu/runs").glob("*/model.json"))
    assert files
    for f in files:
        entry = json.loads(f.read_text())["config"]["camera"]
        cam = DualFisheye.from_dict(entry)
        assert cam == DualFisheye(entry["size"]) and cam.to_dict() == entry, f


def test_missing_keys_take_the_defaults_and_bad_records_name_the_problem():
    assert DualFisheye.from_dict({"size": 8}) == DualFisheye(8)
    old = {"size": 8, "fov": 3.14159, "lens": "equidistant"}  # the tests' fixture datasets
    assert DualFisheye.from_dict(old) == DualFisheye(8, fov=3.14159)
    with pytest.raises(ShapeError, match="size"):
        DualFisheye.from_dict({"fov": math.pi})
    with pytest.raises(LensModelError, match="lens_params"):
        DualFisheye.from_dict({"size": 8, "lens": "kannala_brandt", "lens_params": {"k9": 1.0}})
    with pytest.raises(LensModelError, match="unknown lens"):
        DualFisheye.from_dict({"size": 8, "lens": "pinhole"})


def test_equality_and_hash_follow_the_record():
    a, b = DualFisheye(16), DualFisheye(16)
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    assert {a: 1}[b] == 1
    assert a != DualFisheye(32)
    assert a != DualFisheye(16, fov=math.radians(190))
    assert a != DualFisheye(16, lens="equisolid")
    assert a != DualFisheye(16, T_l=MEASURED_T_L)
    assert DualFisheye(16, lens=KannalaBrandt(0.01)) != DualFisheye(16, lens=KannalaBrandt(0.02))
    assert a != a.to_dict() and a != "camera"


def test_copies_keep_the_camera_and_their_own_vcr():
    cam = DualFisheye(16, fov=math.radians(200), T_l=MEASURED_T_L)
    img = torch.rand(2, 3, 16, 32, generator=torch.Generator().manual_seed(0))
    R = random_rotation(2, generator=torch.Generator().manual_seed(1))
    want = cam.rotate(img, R)
    for other in (copy.deepcopy(cam), pickle.loads(pickle.dumps(cam))):
        assert other == cam and other.vcr.camera is other
        assert torch.equal(other.rotate(img, R), want)


def test_camera_methods_and_a_standalone_vcr_give_the_same_bits():
    cam = DualFisheye(24, fov=math.radians(190), lens="equisolid")
    img = torch.rand(3, 2, 24, 48, generator=torch.Generator().manual_seed(2))
    R = random_rotation(3, generator=torch.Generator().manual_seed(3))
    vcr = VCR(cam)
    assert torch.equal(vcr.rotate(img, R), cam.rotate(img, R))
    w = vcr.rotation_warp(R)
    assert torch.equal(w.grid, cam.rotation_warp(R).grid) and torch.equal(w.valid, cam.rotation_warp(R).valid)
    assert torch.equal(vcr.warp(img, w, mode="nearest"), cam.warp(img, w, mode="nearest"))
    assert exdof.Warp is exdof.geometry.vcr.Warp


def test_pixel_rays_shared_or_copied():
    cam = DualFisheye(8)
    shared, circle = cam.pixel_rays(torch.float64, copy=False)
    again, _ = cam.pixel_rays(torch.float64, copy=False)
    fresh, fresh_circle = cam.pixel_rays(torch.float64)
    assert again is shared and fresh.data_ptr() != shared.data_ptr()
    assert torch.equal(fresh, shared) and torch.equal(fresh_circle, circle) and torch.equal(circle, cam.circle_mask())
    fresh.zero_()  # a copy may be modified without touching the camera
    assert torch.equal(cam.pixel_rays(torch.float64)[0], shared)
