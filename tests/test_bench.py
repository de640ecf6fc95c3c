"""`syncviolin bench` runs its five measurements and writes what it prints (a short run)."""

import json

from realtime import cli


def test_bench_short_run(test_models, tmp_path, capsys):
    out = tmp_path / "bench"
    rc = cli.main(["bench", "--model", str(test_models[0]), "--seconds", "2", "--max-streams", "2",
                   "--stream-seconds", "2", "--floor-seconds", "1", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    res = json.loads((out / "bench.json").read_text())
    assert 0 < res["step_ms"]["p50"] <= res["step_ms"]["p99"]
    rep = res["replay"]
    assert rep["frames"] >= 100 and rep["received_datagrams"] >= rep["frames"]
    assert 0 < rep["latency_ms"]["p50"] <= rep["latency_ms"]["p99"] <= rep["latency_ms"]["max"]
    rf = res["realtime_factor"]
    assert 0 < rf["rtf"] < 1 and len(rf["passes"]) == 5
    assert min(rf["passes"]) <= rf["rtf"] <= max(rf["passes"])
    by = rf["by_receiver"]
    assert list(by) == ["sleeping", "polling", "none", "vmc"]
    assert all(len(v["passes"]) == 5 for v in by.values())
    assert all(v["softirq_share"] is None or 0 <= v["softirq_share"] <= 1 for v in by.values())
    assert by["sleeping"]["rtf"] == rf["rtf"] and rf["received_datagrams"] >= 5 * 2 * 2000  # 5 passes' frames
    assert res["streams"]["tried"] and res["streams"]["max_realtime_streams"] <= 2
    wf = res["wakeup_floor_ms"]
    assert wf["ticks"] >= 50 and 0 <= wf["p50"] <= wf["p99"] <= wf["max"] and 0 <= wf["late_over_5ms"] <= 1
    for ev in ("bow_change", "note_onset"):
        assert res["response"][ev]["events"] > 0
    on = res["response"]["note_onset"]
    assert on["events_sent"] > 0 and 0 < on["precision"] <= 1 and 0 < on["recall"] <= 1 and 0 < on["f1"] <= 1
    bc = res["response"]["bow_change"]
    assert bc["changes_sent"] >= 0 and bc["labelled_changes"] > 0 and 0 <= bc["precision"] <= 1
    assert bc["events_sent"] <= bc["changes_sent"] + 1  # held codes change no more often than the frame codes
    assert (out / "latency_histogram.png").stat().st_size > 5000
    for line in ("step cost", "replay latency", "real-time factor", "streams", "floor", "response"):
        assert line in text


def test_bench_only_some_parts(test_models, tmp_path, capsys):
    out = tmp_path / "bench"
    assert cli.main(["bench", "--model", str(test_models[0]), "--only", "step, floor", "--floor-seconds", "1",
                     "--out", str(out)]) == 0
    text = capsys.readouterr().out
    res = json.loads((out / "bench.json").read_text())
    assert {"step_ms", "wakeup_floor_ms"} <= set(res)
    assert not {"replay", "realtime_factor", "streams"} & set(res)
    assert "step cost" in text and "floor" in text and "replay latency" not in text
    # the pitch tracker's and the decoder's own costs are measured every time, on what the demo sounds
    assert 0 < res["pitch"]["cost_us"]["p50"] <= res["pitch"]["cost_us"]["p99"]
    dc = res["decoder"]["cost_us"]
    assert 0 < dc["p50"] <= dc["p99"] and 0.5 < dc["decoded_share"] <= 1  # the demo is mostly heard notes
    assert "the fingering decoder" in text
    vc = res["vmc"]["cost_us"]  # … and the vmc profile's
    assert all(0 < vc[k]["p50"] <= vc[k]["p99"] for k in ("retarget", "props", "encode", "all"))
    assert vc["frames"] > 500 and 0 < vc["share_of_real_time"] < 0.02 and "the vmc profile, a frame" in text
    assert not (out / "latency_histogram.png").exists()  # no replay, no histogram
    assert cli.main(["bench", "--model", str(test_models[0]), "--only", "step,speed", "--out", str(out)]) == 2
    assert "expected a comma-separated list of step, replay, rtf" in capsys.readouterr().err
