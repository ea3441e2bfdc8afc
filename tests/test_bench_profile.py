"""bench/profile_gpu.py: the Perfetto kernel table sums device-stream kernels by normalised name."""

import gzip
import json

from bench.profile_gpu import kernel_table


def _write_trace(tmp_path, events):
    run = tmp_path / "plugins" / "profile" / "2026_12_15"
    run.mkdir(parents=True)
    with gzip.open(run / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": events}, f)


def test_kernel_table_sums_stream_kernels_by_normalised_name(tmp_path):
    meta = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}},
        {"ph": "M", "pid": 2, "tid": 10, "name": "thread_name", "args": {"name": "Stream #13(Compute)"}},
        {"ph": "M", "pid": 2, "tid": 11, "name": "thread_name", "args": {"name": "XLA Ops"}},
    ]
    x = lambda pid, tid, name, dur: {"ph": "X", "pid": pid, "tid": tid, "ts": 0.0, "dur": dur, "name": name}  # noqa: E731
    events = meta + [
        x(2, 10, "loop_add_fusion.12", 300.0), x(2, 10, "loop_add_fusion_3", 100.0),  # one kind, two ids
        x(2, 10, "gemm_fusion_dot.1.2", 600.0),
        x(2, 11, "fusion.12", 999.0),  # the op line repeats kernel time: not counted
        x(1, 5, "PjitFunction(step)", 5000.0),  # host events: not counted
    ]
    _write_trace(tmp_path, events)
    table = kernel_table(str(tmp_path))
    assert table["device_ms"] == 1.0
    assert table["rows"] == [("gemm_fusion_dot", 0.6, 1, 0.6), ("loop_add_fusion", 0.4, 2, 0.4)]
    assert table["threads_ms"]["XLA Ops"] == 0.999


def test_kernel_table_without_a_trace_says_so(tmp_path):
    table = kernel_table(str(tmp_path))
    assert table["device_ms"] is None and table["rows"] == [] and "no perfetto trace" in table["note"]
