"""The live-view tools (the `view` extra, rerun-sdk): `matmap view --server ADDR --session ID`
follows a session on a running server (its map and region boxes, refreshed every few seconds),
`matmap view FILE.rrd` opens a recording. The view itself (entities, destinations) is
matmap.service.live_view.MapView, shared with `matmap map --rerun`, `matmap demo --rerun` and the
server's own `--live-view` option.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from matmap.service.live_view import MapView, _rerun, confidence_colors  # noqa: F401 (the view itself)


def follow(server: str, session_id: str, destination: str, *, token: Optional[str] = None, every_s: float = 2.0,
           updates: int = 0, color_by: str = "material") -> int:
    """`matmap view --server ADDR --session ID`: the live map of a session on a running server,
    fetched every `every_s` (ExportMap voxels) and logged with its region boxes on an `update`
    timeline, until the session closes (or after `updates` fetches). Returns the fetches made."""
    import io
    import time

    from matmap.client import MatmapClient
    from matmap.service.cli_errors import require_reachable

    require_reachable(server)
    with MatmapClient(server, token=token) as client:
        info = client.model_info()
        view = MapView(destination, classes=list(info.classes), palette=[(c.r, c.g, c.b) for c in info.palette],
                       recording_name=f"matmap session {session_id}")
        done = 0
        try:
            while not updates or done < updates:
                try:
                    voxels = np.load(io.BytesIO(client.export_map(session_id, "voxels_npz")))
                except Exception as exc:  # noqa: BLE001 - a closed session ends the view
                    if done and "NOT_FOUND" in str(getattr(exc, "code", lambda: exc)()):
                        break
                    raise
                view.rec.set_time("update", sequence=done)
                view.semantic_map(voxels["centers"], voxels["labels"], voxels["confidence"],
                                  float(voxels["voxel_size_m"]), color_by=color_by)
                done += 1
                if not updates or done < updates:
                    time.sleep(every_s)
        finally:
            view.close()
    return done


def open_recording(path: Path, web: bool = False) -> None:
    """`matmap view FILE.rrd`: the recording in rerun's viewer (native, or web with --web)."""
    rr = _rerun()
    if not Path(path).is_file():
        from matmap.service.cli_errors import INPUT, CliError
        raise CliError(f"{path}: no such recording (.rrd, written by `matmap map --rerun FILE.rrd`)", INPUT)
    import subprocess
    import sys
    cmd = [sys.executable, "-m", "rerun", str(path)] + (["--web-viewer"] if web else [])
    raise SystemExit(subprocess.call(cmd))
    del rr
