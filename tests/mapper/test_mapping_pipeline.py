"""`bench map` CLI wiring and the benchmark code paths (the frame path itself: test_frame_pipeline.py)."""


def test_bench_map_command_is_registered():
    import typer
    from typer.testing import CliRunner
    from matmap.devkit.commands import register
    app, bench = typer.Typer(), typer.Typer()
    app.add_typer(bench, name="bench")
    register(app, bench)
    out = CliRunner().invoke(app, ["bench", "map", "--help"])
    assert out.exit_code == 0 and "--json" in out.output and "--out" in out.output


def test_bench_pieces_run_at_small_size(tmp_path):
    """The benchmark code paths (timings are not asserted: benchmarks measure, tests check)."""
    from matmap.devkit import bench_map as bench
    q = bench.bench_query(repeats=3, n_side=100)
    assert q["map_voxels"] == 10000 and q["aabb_1m"]["mean_voxels_answered"] == 2500
    assert q["point"]["runs"] == 3
    f = bench.bench_fusion(frames=3, width=80, height=60, progress=False, view_png=tmp_path / "v.png")
    assert 0 < f["single_frame_pixel_accuracy"] < 1 and 0 < f["fused_voxel_accuracy"] <= 1
    assert f["memory"]["bytes_per_voxel"] <= 32 and (tmp_path / "v.png").stat().st_size > 1000
