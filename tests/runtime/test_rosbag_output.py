"""The bag output's fast path (reused arrays and buffers, MCAP records straight to the file) gives
the same bytes as rosbags' own path; the --bag summary names the backend/provider; the bag
throughput benchmark runs without pytest."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rosbags")

import dtd_runtime.ros.bag as rosbag  # noqa: E402
from dtd_runtime.ros import messages as ros  # noqa: E402
from dtd_runtime.cli.infer import main as infer_main  # noqa: E402
from dtd_runtime.ros import process_bag  # noqa: E402
from dtd_runtime.sgm import SGMParams  # noqa: E402
from dtd_runtime.stereo import StereoDepth  # noqa: E402
from dtd_testing.onnx_models import write_model  # noqa: E402
from dtd_testing.bags import (LEFT, MS, RIGHT, camera_infos, scaled_rig, stereo_messages,  # noqa: E402
                                           write_bag)
from dtd_testing import synthetic  # noqa: E402

T0 = 1_700_000_000 * 1_000_000_000
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def rig_pair():
    """The synthetic rig at 320x240: a PointCloud2 of it (1.2 MB) is larger than an MCAP chunk (1 MiB)."""
    rig = scaled_rig(320, 240)
    left, right = synthetic.render_pair(rig)
    return SimpleNamespace(rig=rig, left=left, right=right, infos=camera_infos(rig))


def _bag(tmp_path, rig_pair, kind, n=3):
    stamps = [T0 + i * 100 * MS for i in range(n)]
    return write_bag(tmp_path / f"in_{kind}", kind, stereo_messages(rig_pair.left, rig_pair.right, rig_pair.infos,
                                                                     rig_pair.rig.size, stamps))


def _files(path: Path) -> dict[str, bytes]:
    """Every file of an output bag (a ROS 1 .bag file, or a ROS 2 folder: storage file + metadata.yaml)."""
    if path.is_file():
        return {path.name: path.read_bytes()}
    return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


def _engine():
    return StereoDepth(backend="sgm", sgm_params=SGMParams(num_disparities=48))


# ---------------------------------------------------------------- same bytes as rosbags' own path
@pytest.mark.parametrize("copy_input", [False, True])
@pytest.mark.parametrize("kind", ["mcap", "sqlite3", "ros1"])
def test_fast_output_writes_the_same_bag_as_rosbags(tmp_path, rig_pair, monkeypatch, kind, copy_input):
    bag = _bag(tmp_path, rig_pair, kind)
    suffix = ".bag" if kind == "ros1" else ""
    direct = []
    real = rosbag.mcap_direct_writer
    monkeypatch.setattr(rosbag, "mcap_direct_writer", lambda st: direct.append(real(st)) or direct[-1])
    outputs = {}
    for fast in (True, False):
        monkeypatch.setattr(rosbag, "FAST_OUTPUT", fast)
        out = tmp_path / f"run_{fast}" / f"out{suffix}"  # the same name: metadata.yaml holds it
        out.parent.mkdir()
        summary = process_bag(bag, out, _engine(), LEFT, RIGHT, copy_input=copy_input, progress=False)
        assert summary.pairs_done == 3
        outputs[fast] = _files(out)
    assert outputs[True] == outputs[False]
    assert sum(len(v) for v in outputs[True].values()) > 3 * 320 * 240 * 16  # the point clouds are in there
    # the direct MCAP writer was used (with this rosbags) exactly for the fast MCAP run
    assert [d is not None for d in direct] == ([True] if kind == "mcap" else [False] if kind == "sqlite3" else [])


def _write_mcap(path: Path, sizes: list[int], direct: bool) -> bytes:
    from rosbags.rosbag2 import StoragePlugin, Writer

    writer = Writer(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    if direct:
        storage = writer.storage
        fast = rosbag.mcap_direct_writer(storage)
        assert fast is not None
        storage.write = fast
    ts = rosbag.typestore(2)
    conns = [writer.add_connection(f"/t{i}", "std_msgs/msg/String", typestore=ts) for i in range(2)]
    rng = np.random.default_rng(0)
    for i, size in enumerate(sizes):
        if isinstance(size, tuple):  # ("limit", k): the chunk then holds 1 MiB + k bytes
            size = 2 ** 20 + size[1] - writer.storage.chunk.bio.tell() - 31  # 31: the Message record's header
        writer.write(conns[i % 2], T0 + i * MS, rng.integers(0, 256, size, dtype=np.uint8).tobytes())
    writer.close()
    return (path / f"{path.name}.mcap").read_bytes() + (path / "metadata.yaml").read_bytes()


def test_direct_mcap_records_match_rosbags_at_the_chunk_limit(tmp_path):
    """Message sizes around the 1 MiB chunk limit, with and without small messages pending in the chunk."""
    sizes = [100, 2 ** 20, 5, ("limit", 0), 9, ("limit", 1), ("limit", -1), 3, ("limit", 2), 3_000_000, 7, 7]
    sizes += [2 ** 19, 2 ** 19, 2 ** 19, 1]  # three halves: the third closes the chunk
    (tmp_path / "direct").mkdir()
    (tmp_path / "plain").mkdir()
    assert _write_mcap(tmp_path / "direct" / "bag", sizes, True) == _write_mcap(tmp_path / "plain" / "bag", sizes, False)


def test_reused_builder_gives_the_messages_of_result_messages():
    ts = rosbag.typestore(2)
    types = ros.MessageTypes.from_typestore(ts)
    header = ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](sec=1, nanosec=2),
                                             frame_id="left")
    calib = SimpleNamespace(fx=100.0, baseline=0.1, doffs=1.5, cx=20.0, cy=10.0)
    build, serialize = ros.ResultMessageBuilder(), rosbag.ReusedSerializer(ts, 2)
    rng = np.random.default_rng(3)
    for shape, color_dtype in (((24, 40), np.float32), ((24, 40), None), ((24, 40), np.float64), ((30, 41), np.float32)):
        disp = rng.uniform(0, 30, shape).astype(np.float32)
        mask = disp > 5
        depth = np.where(mask, 10.0 / np.maximum(disp, 1e-3), 0.0).astype(np.float32)
        depth[0, 0] = np.inf
        colors = None if color_dtype is None else rng.uniform(-0.1, 1.1, (*shape, 3)).astype(color_dtype)
        kw = dict(colors=colors, search_range=(0.0, 48.0), delta_d=1 / 16)
        fresh = ros.result_messages(disp, mask, depth, header, calib, types, **kw)
        reused = build(disp, mask, depth, header, calib, types, **kw)
        for name, msgtype in rosbag.OUTPUT_TYPES.items():
            assert bytes(serialize(reused[name], msgtype)) == bytes(ts.serialize_cdr(fresh[name], msgtype)), name


def test_reused_serializer_for_ros1_and_changing_frame_ids():
    ts = rosbag.typestore(1)
    serialize = rosbag.ReusedSerializer(ts, 1)
    Image, Header, Time = (ts.types[t] for t in ("sensor_msgs/msg/Image", "std_msgs/msg/Header",
                                                 "builtin_interfaces/msg/Time"))
    for frame in ("abcdef", "abcde", "a"):  # same or different sizes, different padding
        msg = Image(header=Header(seq=0, stamp=Time(sec=1, nanosec=2), frame_id=frame), height=2, width=3,
                    encoding="mono8", is_bigendian=0, step=3, data=np.arange(6, dtype=np.uint8))
        assert bytes(serialize(msg, "sensor_msgs/msg/Image")) == bytes(ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
    ts2 = rosbag.typestore(2)
    serialize2 = rosbag.ReusedSerializer(ts2, 2)
    Image2, Header2 = ts2.types["sensor_msgs/msg/Image"], ts2.types["std_msgs/msg/Header"]
    for frame in ("abcdef", "abcde", "abcdefg"):
        msg = Image2(header=Header2(stamp=ts2.types["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id=frame),
                     height=2, width=3, encoding="mono8", is_bigendian=0, step=3, data=np.arange(6, dtype=np.uint8))
        assert bytes(serialize2(msg, "sensor_msgs/msg/Image")) == bytes(ts2.serialize_cdr(msg, "sensor_msgs/msg/Image"))


# ---------------------------------------------------------------- the summary names what ran
def _cli(bag, out, *extra):
    return infer_main(["--bag", str(bag), "--left-topic", LEFT, "--right-topic", RIGHT, "--out-bag", str(out),
                       "--no-progress", *extra])


@pytest.mark.parametrize("extra,label", [(["--backend", "sgm", "--num-disparities", "48"], "sgm"),
                                         (["--model", "MODEL"], "onnx (cpu)"),
                                         (["--model", "MODEL", "--providers", "cpu"], "onnx (cpu)")])
def test_bag_summary_names_the_backend_and_provider(tmp_path, rig_pair, capsys, extra, label):
    model = write_model(tmp_path / "m.onnx", 48, 96, kind="absdiff", scale=10.0)
    bag = _bag(tmp_path, rig_pair, "mcap", n=1)
    assert _cli(bag, tmp_path / "out", *[str(model) if a == "MODEL" else a for a in extra]) == 0
    head = capsys.readouterr().out.strip()
    assert f"1 pairs done, 0 skipped, unmatched frames: 0 left, 0 right; {label}: mean latency " in head, head


def test_bag_summary_says_the_provider_that_ran(tmp_path, rig_pair, monkeypatch):
    """The label comes from the results (what ran), as the image-file summary's does."""
    engine = _engine()
    real = engine.predict

    def on_gpu(left, right):
        return SimpleNamespace(**{**vars(real(left, right)), "backend": "onnx", "provider": "CUDAExecutionProvider"})
    monkeypatch.setattr(engine, "predict", on_gpu)
    summary = process_bag(_bag(tmp_path, rig_pair, "mcap", n=1), tmp_path / "out", engine, LEFT, RIGHT,
                          progress=False)
    assert summary.backend == "onnx (cuda)" and "; onnx (cuda): mean latency" in summary.lines()[0]


# ---------------------------------------------------------------- the benchmark
def test_bag_throughput_benchmark_runs_without_pytest(tmp_path):
    """benchmarks.bag_throughput imports the rig from the tests package, which must not need pytest."""
    out = tmp_path / "bench.json"
    script = ("import sys; sys.modules['pytest'] = None; sys.modules['torch'] = None\n"
              "from benchmarks.bag_throughput import main\n"
              f"rc = main(['--pairs', '2', '--repeats', '2', '--size', '160x120', '--out', {str(out)!r}])\n"
              "assert rc in (0, 1), rc\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env=env)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(out.read_text())
    assert report["cpu"] == report["machine"]["cpu"] and report["repeats"] == 2 and report["pairs"] == 2
    assert report["command"].startswith("python -m benchmarks.bag_throughput --pairs 2")
    (row,) = report["results"]
    assert row["engine"] == "sgm" and sorted(row["seconds_all"]) == ["bag", "bag1", "files", "inference"]
    assert all(len(v) == 2 for v in row["seconds_all"].values())
    best = row["seconds_min"]
    assert row["overhead_bag_vs_inference"] == pytest.approx(best["bag"] / best["inference"] - 1)
    per_pair = best["bag"] - best["bag1"]  # 2 pairs: one more pair than bag1
    assert row["overhead_bag_per_pair_vs_inference"] == pytest.approx(per_pair / (best["inference"] / 2) - 1)
    assert row["bag_fixed_s"] == pytest.approx(best["bag1"] - per_pair)
    stereo = np.array(row["bag_stereodepth_seconds_all"])  # the bag runs' own StereoDepth time, < their wall time
    assert stereo.shape == (2,) and (0 < stereo).all() and (stereo < np.array(row["seconds_all"]["bag"])).all()
    assert row["overhead_bag_outside_stereodepth_median"] == pytest.approx(
        np.median(np.array(row["seconds_all"]["bag"]) / stereo) - 1)
    assert sorted(row["cpu_seconds_all"]) == sorted(row["seconds_all"])
