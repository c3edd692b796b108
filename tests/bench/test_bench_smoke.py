"""The benchmark's quick profile as a smoke test: it runs, writes the report,
charts and JSON, and every number in it is finite (no speed assertions)."""
import json
import math

from conftest import run_python


def finite_numbers(x, path="results"):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from finite_numbers(v, f"{path}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from finite_numbers(v, f"{path}[{i}]")
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield path, x


def test_quick_benchmark(tmp_path):
    out = tmp_path / "bench"
    run_python(["-m", "nimbus.bench", "--quick", "--out", str(out)], timeout=900)
    report = (out / "report.md").read_text()
    results = json.loads((out / "results.json").read_text())
    assert report.startswith("# Nimbus benchmark (quick)")
    assert "python3 build.py bench --quick" in report
    assert set(results["scenes"]) == {"cloud", "chromatic_cloud", "fog", "fire"}
    for png in ["equal_time.png", "stability.png"] + [f"convergence_{s}.png" for s in results["scenes"]]:
        assert (out / png).stat().st_size > 1000, png
        assert f"({png})" in report
    numbers = list(finite_numbers(results))
    assert len(numbers) > 100
    bad = [p for p, v in numbers if not math.isfinite(v)]
    assert not bad, bad[:10]
    for scene in results["scenes"].values():
        assert {"cycles", "auto", "delta", "spectral-decomposition"} <= set(scene["equal_time"])
    assert "met" in report and len(results["depth_table"]) == 8
