"""Mapper commands for the `matmap` CLI: `matmap bench map`."""
from __future__ import annotations

import json
from pathlib import Path


def register(app, bench_app) -> None:
    import typer

    @bench_app.command("map")
    def bench_map(
        json_out: bool = typer.Option(False, "--json", help="Print the results as JSON."),
        out: Path = typer.Option(None, "--out", help="Write the JSON here (a file, or a folder -> bench_map.json); "
                                                     "fusion_map_view.png goes beside it."),
        quick: bool = typer.Option(False, "--quick", help="Fewer repeats and frames (a smoke run)."),
    ) -> None:
        """Mapper targets: integrate vs Open3D TSDF, 1M-voxel queries, bytes/voxel, fusion gain, odometry drift."""
        from matmap.mapper.bench import run
        path = None
        if out is not None:
            path = out / "bench_map.json" if (out.is_dir() or str(out).endswith("/")) else out
            path.parent.mkdir(parents=True, exist_ok=True)
        result = run(progress=not json_out, quick=quick, artifacts_dir=None if path is None else path.parent)
        text = json.dumps(result, indent=2)
        if path is not None:
            path.write_text(text + "\n")
        if json_out:
            print(text)
        else:
            _print_summary(result)


def _print_summary(r: dict) -> None:
    from rich.console import Console
    from rich.table import Table
    t = Table(title="matmap bench map")
    for col in ("measure", "value", "target"):
        t.add_column(col)
    i, q, m, f = r["integrate"], r["query"], r["memory"], r["fusion"]
    t.add_row("integrate 640x480x23 @2cm (median ms)", f"{i['ours_update_existing']['median_ms']:.1f}", "")
    t.add_row("Open3D VBG TSDF+colour (median ms)", f"{i['open3d_vbg_tsdf_color']['median_ms']:.1f}", "")
    t.add_row("ratio", f"{i['ratio_median']:.2f}", "<= 1.0")
    t.add_row("ratio at stride 2", f"{i['ratio_stride2_median']:.2f}", "")
    t.add_row("ratio into an empty map", f"{i['ratio_into_empty_map_median']:.2f}", "<= 1.0")
    t.add_row("ratio with 1 mapper thread", f"{i['ratio_1_thread_median']:.2f}", "")
    t.add_row("numpy reference path (median ms)", f"{i['numpy_reference_update_existing']['median_ms']:.1f}", "")
    sv = i["service_540x960_probs500"]
    t.add_row("540x960 depth, 500x500 probs: stride 1 / 2 (median ms)",
              f"{sv['stride1']['median_ms']:.1f} / {sv['stride2']['median_ms']:.1f}", "")
    t.add_row("AABB 1 m query on 1M voxels (median ms)", f"{q['aabb_1m']['median_ms']:.2f}", "<= 5")
    t.add_row("bytes / voxel", f"{m['bytes_per_voxel']:.2f}", "<= 32")
    t.add_row("argmax agreement uint8 vs float32", f"{100 * m['argmax_agreement_uint8_vs_float32']:.3f}%", ">= 99.9%")
    t.add_row("single-frame pixel accuracy", f"{100 * f['single_frame_pixel_accuracy']:.1f}%", "")
    t.add_row("fused voxel accuracy", f"{100 * f['fused_voxel_accuracy']:.1f}%", "")
    t.add_row("fusion gain (points)", f"{f['gain_points']:.1f}", ">= 8")
    o = r["odometry"]
    if "skipped" not in o:
        t.add_row("odometry ATE final (m) / rot (deg)", f"{o['ate_final_m']:.4f} / {o['rot_final_deg']:.3f}", "report")
    s = r.get("odometry_synthetic")
    if s:
        t.add_row("synthetic-orbit odometry ATE final (m) / rot (deg)",
                  f"{s['ate_final_m']:.4f} / {s['rot_final_deg']:.3f}", "report")
    Console().print(t)
