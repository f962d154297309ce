"""``exdof sim preview``: writes the figure; clear errors for bad worlds."""

from __future__ import annotations

import pytest

from exdof.cli.main import main
from exdof.images import read_image


def test_preview_writes_a_figure(tmp_path):
    out = tmp_path / "preview.png"
    assert main(["sim", "preview", "--world", "wheeled/3", "--size", "32", "-o", str(out)]) == 0
    fig = read_image(out)
    assert fig.shape[1] > 300 and fig.shape[2] > 600


def test_preview_rejects_unknown_worlds(tmp_path):
    with pytest.raises(SystemExit, match=r"arm/0\.\.arm/2"):
        main(["sim", "preview", "--world", "arm/9", "-o", str(tmp_path / "p.png")])
