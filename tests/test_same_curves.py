"""benchmarks/same_curves.py compare: equal curves pass, any difference fails, and a metric only the new tree
logs passes only when it is named with --new."""

import json

from conftest import load_script


def _write(run, metrics: dict[str, list[tuple[int, float]]]) -> None:
    for name, rows in metrics.items():
        f = run / "csv" / "scalars" / f"{name}.csv"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text("".join(f"{s},{v}\n" for s, v in rows))


def test_compare_fails_on_any_difference_and_lists_named_new_metrics(tmp_path, capsys):
    mod = load_script("benchmarks/same_curves.py")
    before, after = tmp_path / "before", tmp_path / "after"
    curve = [(1024, 0.5), (2048, 0.25)]
    _write(before / "rnd", {"train/entropy": curve, "time/sps": [(1024, 100.0)]})
    _write(after / "rnd", {"train/entropy": curve, "time/sps": [(1024, 90.0)], "train/frames_from_memory": curve})
    assert mod.main(["compare", str(before), str(after)]) == 1  # a metric the old tree lacks: not the same run
    out = tmp_path / "report.json"
    assert mod.main(["compare", str(before), str(after), "--new", "train/frames_from_memory", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["differ"] == {"rnd": {}} and report["new"] == ["train/frames_from_memory"]
    assert report["metrics"]["rnd"]["train/entropy"]["max_abs_diff"] == 0.0  # timings are not compared
    _write(after / "rnd", {"train/entropy": [(1024, 0.5), (2048, 0.2500001)]})
    assert mod.main(["compare", str(before), str(after), "--new", "train/frames_from_memory"]) == 1
    assert "train/entropy" in capsys.readouterr().out
