"""Synthetic partial scans: multi-view depth rendering, fusion and noise.

Importing this package needs neither pyrender nor open3d: later stages only read scans
(:func:`load_scans`). The renderer lives in :mod:`clothreg.scans.render`, the fusion in
:mod:`clothreg.scans.fusion`, the stage in :mod:`clothreg.scans.stage`.
"""

from clothreg.scans.noise import NOISE_KINDS, add_noise, noise_name
from clothreg.scans.rig import CameraRig, build_rig, resolve_up_axis
from clothreg.scans.settings import RigSettings, ScanSettings
from clothreg.scans.storage import ScanSet, load_scans, save_scans

__all__ = ["NOISE_KINDS", "CameraRig", "RigSettings", "ScanSet", "ScanSettings", "add_noise",
           "build_rig", "load_scans", "noise_name", "resolve_up_axis", "save_scans"]
