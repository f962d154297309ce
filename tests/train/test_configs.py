"""TrainConfig: its parts, their validation, and both layouts of ``config.json`` (the nested one
written now, the flat one of every run written before), read with the same meaning."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest

import exdof
from exdof.errors import ConfigError
from exdof.models.io import read_model_json
from exdof.models.masks import encode_mask, read_mask_file
from exdof.train.configs import FLAT_NAMES, PARTS, OptimConfig, TrainConfig, flat_config, lr_at, resolve, run_config

ROOT = Path(exdof.__file__).resolve().parents[2]
PACKAGE = Path(exdof.__file__).resolve().parent


def _recorded() -> list[tuple[str, dict]]:
    """Every TrainConfig written so far: the results bundle's and the docs' runs, the shipped weights'."""
    found = sorted([*ROOT.glob("results/*/runs/*/config.json"), *ROOT.glob("docs/runs/*/config.json")])
    out = [(str(p.relative_to(ROOT)), json.loads(p.read_text())["config"]) for p in found]
    for prov in sorted((PACKAGE / "assets" / "pretrained").glob("*/provenance.json")):
        for role, rec in json.loads(prov.read_text())["roles"].items():
            out.append((f"{prov.parent.name}/{role}", rec["config"]))
    return out


RECORDED = _recorded()


def test_there_are_recorded_configs():
    assert len(RECORDED) >= 3  # the shipped weights at least (results/ is not in every checkout)


@pytest.mark.parametrize(("name", "raw"), RECORDED, ids=[n for n, _ in RECORDED])
def test_a_flat_config_reads_the_same_and_round_trips(name, raw):
    cfg = TrainConfig.from_dict(raw)
    flat = cfg.flat()
    if "sample" in raw:  # written nested (TrainConfig.to_dict), as runs are now
        now = json.loads(json.dumps(cfg.to_dict()))
        # every recorded field reads back as written; a field added since takes its default
        assert {k: ({f: now[k][f] for f in v} if isinstance(v, dict) else now[k]) for k, v in raw.items()} == raw
    else:  # written flat, as runs were before the composed configs
        assert {k: v for k, v in raw.items() if k != "extra"} == {k: flat[k] for k in raw if k != "extra"}
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg == TrainConfig.from_dict(flat)
    assert json.loads(json.dumps(cfg.to_dict())) == cfg.to_dict()


def test_the_shipped_model_configs_follow_from_the_train_configs():
    for prov in sorted((PACKAGE / "assets" / "pretrained").glob("*/provenance.json")):
        for role, rec in json.loads(prov.read_text())["roles"].items():
            model = read_model_json(prov.parent / role)["config"]
            cfg = TrainConfig.from_dict(rec["config"])
            # What the run resolved from its files and data: the self-view mask made again from
            # its file; the per-step bound (from the data's motion) present exactly when asked for.
            mask = None
            if cfg.sample.self_mask_file and cfg.model != "vunet":
                mask = encode_mask(read_mask_file(cfg.sample.self_mask_file, cfg.net.size))
            bound = model.get("step_bound")
            assert (bound is not None) == (cfg.model != "vunet" and cfg.net.step_bound is not None), role
            made = cfg.model_config(model["camera"], step_bound=tuple(bound) if bound else None, self_mask=mask)
            # The shipped model.json read through its config class: a field added since reads as
            # its default (as loading the weights does).
            shipped = json.loads(json.dumps(type(made)(**model).to_dict()))
            assert json.loads(json.dumps(made.to_dict())) == shipped, role
            assert {k: shipped[k] for k in model} == model, role


def test_run_config_reads_a_run_folder(tmp_path):
    cfg = resolve("vunet", "tiny", data=("d",), out=str(tmp_path))
    (tmp_path / "config.json").write_text(json.dumps({"config": cfg.to_dict()}))
    assert run_config(tmp_path) == cfg
    (tmp_path / "config.json").write_text(json.dumps({"config": {**cfg.flat(), "extra": {}}}))
    assert run_config(tmp_path) == cfg


def test_the_parts_and_flat_names():
    cfg = resolve(
        "envnet", "tiny", data=("d",), out="o", vunet="v", lr=1e-4, horizon=4, goal_max_index=2, max_rotation=0.5
    )
    assert cfg.optim.lr == 1e-4 and cfg.sample.horizon == 4 and cfg.sample.goal_max_index == 2
    assert cfg.net.max_rotation == 0.5 and cfg.model_config().horizon == 4 and cfg.model_config().max_rotation == 0.5
    assert set(cfg.to_dict()) >= set(PARTS) and set(cfg.flat()) == set(FLAT_NAMES)
    # The VUNet's settings are set through the config too.
    v = resolve("vunet", "tiny", data=("d",), out="o", depth_downsample=2, refine=3, max_inverse_depth=5.0)
    m = v.model_config()
    assert (m.depth_downsample, m.refine, m.max_inverse_depth) == (2, 3, 5.0)
    assert flat_config({"optim": {"lr": 0.1}, "lr": 0.2})["lr"] == 0.2  # a flat key overrides


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"mode": "gs"}, "mode must be one of"),
        ({"stride": 0}, "stride must be >= 1, got 0"),
        ({"max_angle": 4.0}, "max_angle must be in"),
        ({"arch": "unet"}, "arch must be one of"),
        ({"lr": 0.0}, "lr must be > 0, got 0.0"),
        ({"batch": 0}, "batch must be >= 1, got 0"),
        ({"keep": 0}, "keep must be >= 1, got 0"),
        ({"val_fraction": 1.5}, "val_fraction must be in"),
        ({"widths": (4, 4)}, "widths must have 5 entries for 16 px"),
        ({"pool_scales": (3,)}, "pool scale 3 must be >= 2 and divide the lens size 16"),
        ({"depth_downsample": 3}, "depth_downsample must be a power of two"),
        ({"precision": "fp16"}, "precision must be one of"),
    ],
)
def test_errors_name_the_field_and_value(overrides, match):
    with pytest.raises(ConfigError, match=match):
        resolve("vunet", "tiny", data=("d",), out="o", **overrides)


def test_from_dict_errors():
    with pytest.raises(ConfigError, match=r"unknown TrainConfig fields \['learning_rate'\]"):
        TrainConfig.from_dict({"model": "vunet", "data": ["d"], "out": "o", "widths": [4] * 5, "learning_rate": 1})
    with pytest.raises(ConfigError, match=r"needs \['out'\]"):
        TrainConfig.from_dict({"model": "vunet", "data": ["d"]})
    with pytest.raises(ConfigError, match="preset must be one of"):
        resolve("vunet", "huge", data=("d",), out="o")


def test_a_run_with_a_flat_config_resumes_with_the_same_settings(tmp_path):
    """The resume check reads a flat config.json as the nested one: same settings pass, another
    lr does not, and a setting the old file lacks reads as its default."""
    from exdof.train.run import TrainError, _check_resumable

    cfg = resolve("envnet", "tiny", data=("d",), out=str(tmp_path), vunet="v", reverse_goals=0.5)
    flat = {**cfg.flat(), "extra": {}}
    del flat["depth_downsample"]  # written before the setting existed
    (tmp_path / "config.json").write_text(json.dumps({"config": flat}))
    _check_resumable(tmp_path, cfg)
    _check_resumable(tmp_path, resolve("envnet", "tiny", data=("d",), out="o", vunet="v", reverse_goals=0.5, steps=9))
    with pytest.raises(TrainError, match=r"another configuration \(lr: 0.001 -> 0.5\)"):
        _check_resumable(
            tmp_path, resolve("envnet", "tiny", data=("d",), out="o", vunet="v", reverse_goals=0.5, lr=0.5)
        )


def test_precision_resolves_per_device():
    """``auto`` is bf16 only on a CPU with native bf16 (never on another device); fp32 and bf16
    are what they say; a config written before the settings existed reads their defaults."""
    import torch

    from exdof.train.configs import OptimConfig, autocast_dtype

    cpu, meta = torch.device("cpu"), torch.device("meta")
    assert autocast_dtype("fp32", cpu) is None and autocast_dtype("bf16", cpu) is torch.bfloat16
    assert autocast_dtype("auto", meta) is None
    native = bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    assert autocast_dtype("auto", cpu) is (torch.bfloat16 if native else None)
    assert OptimConfig().precision == "auto" and OptimConfig().channels_last
    old = resolve("vunet", "tiny", data=("d",), out="o").to_dict()
    del old["optim"]["precision"], old["optim"]["channels_last"]
    assert TrainConfig.from_dict(old).optim == OptimConfig(**{**old["optim"]})


def test_goal_roi_is_objnets_and_reaches_its_network():
    from exdof.cli.main import build_parser
    from exdof.cli.train import config_from_args
    from exdof.train.configs import DEFAULT_ROI

    cfg = resolve("objnet", "tiny", data=("d",), out="o", vunet="v", goal_roi=True)
    assert cfg.net.goal_roi and cfg.model_config().goal_roi == DEFAULT_ROI
    assert resolve("objnet", "tiny", data=("d",), out="o", vunet="v").model_config().goal_roi is None
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    for model in ("envnet", "il"):
        with pytest.raises(ConfigError, match="goal_roi"):
            resolve(model, "tiny", data=("d",), out="o", vunet="v", goal_roi=True)
    argv = ["train", "objnet", "--data", "d", "--out", "o", "--vunet", "v", "--preset", "tiny", "--goal-roi"]
    assert config_from_args(build_parser().parse_args(argv)).net.goal_roi


def test_lr_at_is_constant_then_a_half_cosine():
    const = OptimConfig(steps=100, lr=1e-3)
    assert all(lr_at(const, s) == 1e-3 for s in range(100))
    o = OptimConfig(steps=100, lr=1e-3, lr_decay=40)
    lrs = [lr_at(o, s) for s in range(100)]
    assert lrs[:61] == [1e-3] * 61  # steps 0..60: constant (60 is the decay's first, at lr)
    assert all(b < a for a, b in itertools.pairwise(lrs[60:]))  # then strictly down
    assert lrs[80] == pytest.approx(0.5e-3) and 0 < lrs[99] < 2e-6
    with pytest.raises(ConfigError, match="lr_decay"):
        OptimConfig(steps=10, lr_decay=11)
