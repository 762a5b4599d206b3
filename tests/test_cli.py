"""The rpt-torchrl command."""

import numpy as np
from PIL import Image

from rpt_torchrl.cli import main


def test_render_writes_a_contact_sheet(tmp_path):
    out = tmp_path / "frames.png"
    assert main(["render", "--task", "pick", "--out", str(out), "--image-size", "32", "--columns", "4"]) == 0
    image = np.asarray(Image.open(out))
    # 3 camera rows of 32 px (+ 2 px gaps), 4 columns of 32 px.
    assert image.shape == (3 * 32 + 4, 4 * 32 + 6, 3)
    assert image.std() > 10  # not a blank picture


def test_render_rejects_a_bad_camera(tmp_path, capsys):
    code = main(["render", "--task", "pick", "--out", str(tmp_path / "x.png"), "--cameras", "hand,top"])
    assert code == 2
    assert "allowed: ['hand', 'left', 'right']" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
