"""``exdof data info`` and ``exdof data preview`` on a small simulated dataset."""

from __future__ import annotations

import pytest

from exdof.cli.main import main
from exdof.data.report import dataset_info
from exdof.images import read_image
from exdof.sim.collect import collect


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("gs") / "ds"
    collect("wheeled", ["wheeled/2"], 12, out, size=16)
    return out


def test_info_counts_and_figure(ds, tmp_path, capsys):
    info = dataset_info(ds)
    assert info["episodes"] == 1 and info["frames"] == 12 and info["robot"] == "wheeled"
    assert info["seconds"] == pytest.approx(11 / 3.0) and info["metres"] > 0.5
    fig = tmp_path / "info.png"
    assert main(["data", "info", str(ds), "-o", str(fig)]) == 0
    assert "1 episodes, 12 frames" in capsys.readouterr().out
    assert read_image(fig).shape[2] > 500


def test_preview_figure(ds, tmp_path):
    fig = tmp_path / "preview.png"
    assert main(["data", "preview", str(ds), "-o", str(fig), "--index", "2"]) == 0
    img = read_image(fig)
    assert img.shape[1] > 400 and img.shape[2] > 800
    assert main(["data", "preview", str(ds), "-o", str(tmp_path / "x.txt")]) == 2  # not a figure format
