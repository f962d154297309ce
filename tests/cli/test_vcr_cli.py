"""``exdof vcr``: the quick-start command, its outputs and its error messages."""

from __future__ import annotations

import subprocess
import sys

import torch

from exdof import DualFisheye, rpy_to_matrix
from exdof.assets import EXAMPLE_IMAGE, example_image, render_example
from exdof.cli.main import main
from exdof.images import read_image, write_image


def test_shipped_example_is_what_the_renderer_makes():
    shipped = example_image()
    assert shipped.shape == (3, 256, 512) and shipped.dtype == torch.uint8
    diff = (shipped.int() - render_example().int()).abs()
    assert diff.max() <= 1  # uint8 rounding across platforms at most


def test_rotation_matches_library(tmp_path):
    out = tmp_path / "rot.png"
    assert main(["vcr", str(EXAMPLE_IMAGE), "--roll", "68", "--yaw", "88", "-o", str(out)]) == 0
    got = read_image(out)
    img = example_image()
    R = rpy_to_matrix(torch.tensor([68.0, 0.0, 88.0], dtype=torch.float64).deg2rad()).float()
    assert torch.equal(got, DualFisheye(256).rotate(img, R))
    # Degrees, not radians: a 68 rad roll would be a different image.
    R_rad = rpy_to_matrix(torch.tensor([68.0, 0.0, 88.0], dtype=torch.float64)).float()
    assert not torch.equal(got, DualFisheye(256).rotate(img, R_rad))


def test_grid_figure_and_default_image(tmp_path):
    out = tmp_path / "grid.png"
    assert main(["vcr", "--grid", "-o", str(out)]) == 0
    fig = read_image(out)
    assert fig.shape[1] > 500 and fig.shape[2] > 500


def test_clear_errors(tmp_path, capsys):
    assert main(["vcr", str(tmp_path / "missing.png"), "-o", str(tmp_path / "o.png")]) == 2
    assert "no such image file" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    assert main(["vcr", str(bad), "-o", str(tmp_path / "o.png")]) == 2
    assert "cannot read" in capsys.readouterr().err
    square = write_image(tmp_path / "square.png", torch.zeros(3, 32, 32, dtype=torch.uint8))
    assert main(["vcr", str(square), "-o", str(tmp_path / "o.png")]) == 2
    assert "twice as wide as high" in capsys.readouterr().err


def test_bad_angles_exit_nonzero():
    proc = subprocess.run(
        [sys.executable, "-m", "exdof.cli.main", "vcr", "--pitch", "up", "-o", "x.png"], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "not an angle in degrees" in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "exdof.cli.main", "vcr", "--fov", "45", "-o", "x.png"], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "fov must be between" in proc.stderr


def test_the_command_line_starts_without_torch_and_its_copies_agree():
    """The ``exdof`` command imports no torch before a command runs (so a wrong address fails at
    once), and the constants it keeps for that are the library's."""
    import subprocess
    import sys

    from exdof.assets import EXAMPLE_IMAGE as LIBRARY_EXAMPLE
    from exdof.cli import demo, vcr
    from exdof.models.pretrained import PRETRAINED_PRESET

    code = "import sys, exdof, exdof.cli.main; print('torch' in sys.modules)"
    assert (
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
        == "False"
    )
    assert vcr.EXAMPLE_IMAGE == LIBRARY_EXAMPLE and demo.SHIPPED == PRETRAINED_PRESET
    import exdof

    assert exdof.DualFisheye(8).size == 8 and "DualFisheye" in dir(exdof)
