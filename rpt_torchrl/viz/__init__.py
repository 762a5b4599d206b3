"""Pictures a person looks at: contact sheets of camera frames, learning curves."""

from rpt_torchrl.viz.contact_sheet import contact_sheet, save_png
from rpt_torchrl.viz.curves import plot_curves

__all__ = ["contact_sheet", "plot_curves", "save_png"]
