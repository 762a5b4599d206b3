"""Pictures a person looks at: contact sheets of camera frames."""

from rpt_torchrl.viz.contact_sheet import contact_sheet, save_png

__all__ = ["contact_sheet", "save_png"]
