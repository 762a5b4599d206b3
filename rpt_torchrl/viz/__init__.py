"""Pictures a person looks at: contact sheets of camera frames, learning curves, episode videos."""

from rpt_torchrl.viz.contact_sheet import contact_sheet, save_png
from rpt_torchrl.viz.curves import plot_curves, smoothed
from rpt_torchrl.viz.video import save_gif, side_by_side

__all__ = ["contact_sheet", "plot_curves", "save_gif", "save_png", "side_by_side", "smoothed"]
