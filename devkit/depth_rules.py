"""One depth-scale rule for every command (`segment --depth`, `map`, the demo's folders), and the
sentence that says which one was used: depth units per metre are

1. --depth-scale when given;
2. 5000 for a TUM RGB-D folder (rgb.txt / depth.txt beside the images; TUM stores 1/5000 m);
3. 1000 otherwise: 16-bit PNGs in millimetres (Redwood/Open3D folders, most RGB-D cameras).
ROS 2 bags carry their own unit in the depth encoding (16UC1 mm, 32FC1 m; REP 118).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from matmap.service.cli_errors import USAGE, CliError

TUM_SCALE = 5000.0
MM_SCALE = 1000.0


def _explicit(value: Optional[float]) -> Optional[tuple[float, str]]:
    if value is None:
        return None
    if not value > 0:
        raise CliError(f"--depth-scale must be > 0 depth units per metre, got {value:g}", USAGE)
    return float(value), f"--depth-scale {value:g}"


def is_tum_folder(folder: Path) -> bool:
    return (folder / "rgb.txt").is_file() or (folder / "depth.txt").is_file()


def for_folder(folder: Path, explicit: Optional[float]) -> tuple[float, str]:
    """(units per metre, why) for a recorded RGB-D folder."""
    chosen = _explicit(explicit)
    if chosen:
        return chosen
    if is_tum_folder(folder):
        return TUM_SCALE, "TUM layout: rgb.txt/depth.txt in the folder"
    return MM_SCALE, "16-bit millimetres, the default; TUM folders use 5000"


def for_depth_image(path: Path, explicit: Optional[float]) -> tuple[float, str]:
    """(units per metre, why) for one depth image: its folder (or the one above, for TUM's
    depth/ subfolder) decides as for_folder does."""
    chosen = _explicit(explicit)
    if chosen:
        return chosen
    here = Path(path).resolve().parent
    for folder in (here, here.parent):
        if is_tum_folder(folder):
            return TUM_SCALE, f"TUM layout: {folder.name}/ has rgb.txt/depth.txt"
    return for_folder(here, None)


def sentence(scale: float, why: str) -> str:
    return f"depth scale {scale:g} units/m ({why})"
