"""dtd-batch on a local Ray (2 CPUs): dtd-infer's bytes, the manifest, resume, a bad pair, a killed worker.

Without the [ray] extra these tests skip here and fail under CI (CI / DTD_REQUIRE_FIXTURES)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.fixtures import fixtures_required

try:
    import ray  # noqa: F401
except ImportError:
    if fixtures_required():
        pytest.fail("the [ray] extra is missing (pip install -e '.[ray]'): dtd-batch cannot be tested",
                    pytrace=False)
    pytest.skip("the [ray] extra is not installed", allow_module_level=True)

from dtd_runtime.cli.batch import main as batch_main  # noqa: E402
from dtd_runtime.cli.infer import main as infer_main  # noqa: E402
from dtd_runtime.errors import EXIT_CODES  # noqa: E402
from dtd_testing.onnx_models import write_model  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CALIB = ["--focal", "500", "--baseline", "0.2"]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    import ray

    from dtd_runtime.batch.run import init_ray

    init_ray(None, num_cpus=3)  # this machine's 2 cores, plus one logical CPU for the I/O tasks
    yield
    ray.shutdown()


def _pairs(folder: Path, n: int = 4, size=(96, 240), shift: int = 5) -> tuple[Path, Path]:
    rng = np.random.default_rng(7)
    left, right = folder / "L", folder / "R"
    left.mkdir(parents=True), right.mkdir(parents=True)
    for i in range(n):
        texture = cv2.GaussianBlur(rng.integers(0, 255, (size[0], size[1] + 20), dtype=np.uint8), (3, 3), 0)
        cv2.imwrite(str(left / f"p{i:02d}.png"), texture[:, :size[1]])
        cv2.imwrite(str(right / f"p{i:02d}.png"), texture[:, shift:shift + size[1]])
    return left, right


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())
            if p.is_file() and p.name != "manifest.jsonl"}


def _manifest(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "manifest.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("engine", ["sgm", "onnx"])
def test_outputs_are_dtd_infers_bytes(tmp_path, capsys, engine):
    left, right = _pairs(tmp_path)
    extra = ["--backend", "sgm", "--num-disparities", "32"] if engine == "sgm" else \
        ["--model", str(write_model(tmp_path / "m.onnx", kind="absdiff", scale=30.0))]
    assert infer_main([str(left), str(right), *CALIB, *extra, "--save", "npy,depth,png16,preview,mask,ply",
                       "--out-dir", str(tmp_path / "infer"), "--no-progress"]) == 0
    code = batch_main([str(left), str(right), *CALIB, *extra, "--save", "npy,depth,png16,preview,mask,ply",
                       "--out-dir", str(tmp_path / "batch"), "--workers", "2", "--threads", "1", "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert _digests(tmp_path / "batch") == _digests(tmp_path / "infer")
    rows = _manifest(tmp_path / "batch")
    assert sorted(r["stem"] for r in rows) == [f"p{i:02d}" for i in range(4)]
    for r in rows:
        assert r["status"] == "done" and r["error"] == "" and r["latency"] > 0 and r["worker"]
        assert sorted(r["files"]) == sorted(f for f in _digests(tmp_path / "infer") if f.startswith(r["stem"]))
    assert "4 pairs done, 0 failed, 0 skipped" in out and "pairs/s" in out


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_a_bag_split_over_two_workers_gives_dtd_infers_bag(tmp_path, capsys, kind):
    """Five pairs in parts of two on two workers, the input copied: the bag dtd-infer writes, byte for byte."""
    pytest.importorskip("rosbags")
    from dtd_testing.bags import LEFT, RIGHT, camera_infos, scaled_rig, stereo_messages, write_bag
    from dtd_testing import synthetic

    rig = scaled_rig(160, 120)
    l, r = synthetic.render_pair(rig)
    stamps = [10 ** 18 + i * 10 ** 8 for i in range(5)]
    right_stamps = [s + (i % 2) * 2 * 10 ** 6 for i, s in enumerate(stamps)]  # every other right frame 2 ms late
    bag = write_bag(tmp_path / "drive", kind, stereo_messages(l, r, camera_infos(rig), rig.size, stamps, right_stamps))
    args = ["--left-topic", LEFT, "--right-topic", RIGHT, "--backend", "sgm", "--num-disparities", "32", "--copy-input"]
    name = "out.bag" if kind == "ros1" else "out"
    (tmp_path / "infer").mkdir()
    assert infer_main(["--bag", str(bag), *args, "--out-bag", str(tmp_path / "infer" / name)]) == 0
    assert batch_main(["--bag", str(bag), *args, "--out-bag", str(tmp_path / name), "--workers", "2", "--threads",
                       "1", "--part-pairs", "2"]) == 0, capsys.readouterr()
    *pairs, row = _manifest(tmp_path / f"{name}.batch")
    assert row["kind"] == "bag" and row["status"] == "done" and row["pairs_done"] == 5
    def digests(path: Path) -> dict[str, str]:  # a ROS 1 bag is a file, a ROS 2 bag a folder
        return {path.name: hashlib.sha256(path.read_bytes()).hexdigest()} if path.is_file() else _digests(path)

    assert digests(tmp_path / name) == digests(tmp_path / "infer" / name)
    assert [p["stamp"] for p in pairs] == [s / 1e9 for s in stamps] and all(p["status"] == "done" for p in pairs)
    assert len({p["worker"] for p in pairs}) == 2  # three parts on two idle actors: both took one
    assert not list(tmp_path.glob(".*parts*")) and not list(tmp_path.glob(".*tmp*"))
    assert "5 pairs done, 0 failed" in capsys.readouterr().out


def test_a_second_run_skips_what_is_done_and_redoes_what_is_missing(tmp_path, capsys):
    left, right = _pairs(tmp_path, n=3)
    argv = [str(left), str(right), *CALIB, "--backend", "sgm", "--num-disparities", "32", "--out-dir",
            str(tmp_path / "out"), "--no-progress"]
    assert batch_main(argv) == 0
    first = _digests(tmp_path / "out")
    assert batch_main(argv) == 0
    assert "0 pairs done, 0 failed, 3 skipped" in capsys.readouterr().out
    # an interrupted run: p01's manifest line torn, its files gone -> only p01 runs again
    lines = (tmp_path / "out" / "manifest.jsonl").read_text().splitlines()
    kept = [line for line in lines if '"stem": "p01"' not in line]
    (tmp_path / "out" / "manifest.jsonl").write_text("\n".join(kept) + "\n" + '{"key": "torn')
    for f in (tmp_path / "out").glob("p01_*"):
        f.unlink()
    assert batch_main(argv) == 0
    assert "1 pairs done, 0 failed, 2 skipped" in capsys.readouterr().out
    assert _digests(tmp_path / "out") == first
    assert sum(r["status"] == "done" for r in _manifest_lenient(tmp_path / "out")) == 3


def _manifest_lenient(folder):
    rows = []
    for line in (folder / "manifest.jsonl").read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            pass
    return rows


def test_a_bad_pair_is_recorded_and_the_run_goes_on(tmp_path, capsys):
    left, right = _pairs(tmp_path, n=3)
    (left / "p01.png").write_bytes(b"not a png")
    code = batch_main([str(left), str(right), *CALIB, "--backend", "sgm", "--num-disparities", "32", "--out-dir",
                       str(tmp_path / "out"), "--no-progress"])
    captured = capsys.readouterr()
    assert code == EXIT_CODES["input"]
    rows = {r["stem"]: r for r in _manifest(tmp_path / "out")}
    assert rows["p01"]["status"] == "failed" and rows["p01"]["exit_code"] == EXIT_CODES["input"]
    assert "p01.png" in rows["p01"]["error"] and rows["p01"]["files"] == []
    assert rows["p00"]["status"] == rows["p02"]["status"] == "done"
    assert not list((tmp_path / "out").glob("p01_*"))
    assert "2 pairs done, 1 failed" in captured.out


def test_inputs_file_gives_each_input_its_folder(tmp_path, capsys):
    a_l, a_r = _pairs(tmp_path / "a", n=2)
    b_l, b_r = _pairs(tmp_path / "b", n=2)
    lst = tmp_path / "inputs.txt"
    lst.write_text(f"# two folders\n{a_l} {a_r}\n{b_l} {b_r}\n")
    assert batch_main(["--inputs", str(lst), *CALIB, "--backend", "sgm", "--num-disparities", "32",
                       "--out-dir", str(tmp_path / "out"), "--no-progress"]) == 0
    folders = sorted(p.name for p in (tmp_path / "out").iterdir() if p.is_dir())
    assert len(folders) == 2 and all(f.endswith("_L") for f in folders)
    assert len(_manifest(tmp_path / "out")) == 4


def test_usage_errors(tmp_path, capsys):
    left, right = _pairs(tmp_path, n=1)
    assert batch_main([str(left), str(right), "--backend", "sgm"]) == EXIT_CODES["usage"]
    assert "needs --out-dir" in capsys.readouterr().err
    assert batch_main(["--demo", "--out-dir", str(tmp_path / "o")]) == EXIT_CODES["usage"]
    assert batch_main([str(left), str(right), "--pairs", "x.txt", "--out-dir", str(tmp_path / "o")]) == EXIT_CODES["usage"]


def _run_and_kill(argv: list[str], ready, actor: str) -> tuple[str, int]:
    """dtd-batch ``argv`` with one worker of one thread in a subprocess; SIGKILL the process whose command line
    matches the regex ``actor`` once ``ready()``; the run must still succeed. Returns (its stdout, the pid killed)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "dtd_runtime.cli.batch", *argv, "--workers", "1", "--threads", "1",
                             "--no-progress"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.monotonic() + 240
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        if ready():
            pids = subprocess.run(["pgrep", "-f", actor], capture_output=True, text=True).stdout.split()
            if pids:
                killed = int(pids[0])
                os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    stdout, stderr = proc.communicate(timeout=300)
    assert killed is not None, "no worker process to kill: " + stderr[-2000:]
    assert proc.returncode == 0, stderr[-3000:]
    return stdout, killed


def _pid(worker: str) -> int:
    return int(worker.rsplit(":", 1)[1])


def test_a_killed_worker_is_replaced_and_every_pair_is_written_once(tmp_path):
    """SIGKILL the actor's process while it runs; Ray restarts it and reruns its task."""
    left, right = _pairs(tmp_path, n=10, size=(240, 480))
    out = tmp_path / "out"
    # killed while it runs a pair (the actor runs ahead of the writes: the manifest is no signal)
    _, killed = _run_and_kill([str(left), str(right), *CALIB, "--backend", "sgm", "--num-disparities", "128",
                               "--out-dir", str(out)], lambda: True, r"MapWorker.*\.submit")
    rows = _manifest(out)
    assert sorted(r["stem"] for r in rows) == [f"p{i:02d}" for i in range(10)]  # each pair exactly once
    assert all(r["status"] == "done" for r in rows)
    assert any(_pid(r["worker"]) != killed for r in rows), rows  # the replacement ran pairs
    assert len(list(out.glob("*_disparity.npy"))) == 10 and not list(out.glob(".*tmp*"))


def test_a_killed_bag_worker_is_replaced_and_every_pair_is_in_the_bag_once(tmp_path):
    """SIGKILL the actor running a bag's parts once a part is written; Ray restarts it and reruns its part."""
    pytest.importorskip("rosbags")
    from dtd_testing.bags import LEFT, RIGHT, camera_infos, scaled_rig, stereo_messages, write_bag
    from dtd_testing import synthetic

    rig = scaled_rig(480, 240)
    l, r = synthetic.render_pair(rig)
    stamps = [10 ** 18 + i * 10 ** 8 for i in range(8)]
    bag = write_bag(tmp_path / "drive", "ros1", stereo_messages(l, r, camera_infos(rig), rig.size, stamps))
    args = ["--left-topic", LEFT, "--right-topic", RIGHT, "--backend", "sgm", "--num-disparities", "128"]
    assert infer_main(["--bag", str(bag), *args, "--out-bag", str(tmp_path / "infer.bag"), "--no-progress"]) == 0
    stdout, killed = _run_and_kill(["--bag", str(bag), *args, "--out-bag", str(tmp_path / "out.bag"), "--part-pairs",
                                    "2"], lambda: bool(list(tmp_path.glob(".out.bag.parts/part-*.bin"))), "_BagEngine")
    *pairs, row = _manifest(tmp_path / "out.bag.batch")
    assert [p["stamp"] for p in pairs] == [s / 1e9 for s in stamps]  # each pair exactly once, in order
    assert {_pid(p["worker"]) for p in pairs} - {killed}, pairs  # the replacement ran parts
    assert (tmp_path / "out.bag").read_bytes() == (tmp_path / "infer.bag").read_bytes()
    assert "8 pairs done, 0 failed" in stdout


def test_the_decode_runs_in_the_actors_process(tmp_path):
    """Ray Data fuses the decode map into the actor stage: one operator, so decoded images never cross the object
    store (the run's stats name the fused operator)."""
    from dtd_runtime.batch.plan import BatchInput, expand, task_row
    from dtd_runtime.batch.run import pair_dataset

    left, right = _pairs(tmp_path, n=2)
    plan = expand([BatchInput(left=str(left), right=str(right))], tmp_path / "out", subfolders=False)
    ds = pair_dataset([task_row(t) for t in plan.pairs], engine={"backend": "sgm", "threads": 1}, save=("npy",),
                      calibration=None, workers=1, threads=1, max_pixels=10 ** 7, ply_binary=True)
    rows = list(ds.iter_rows())
    assert [r["status"] for r in rows] == ["done", "done"]
    assert "Map(_decode)->MapBatches(_Predict)" in ds.stats()


CLUSTER_RUN = """
import sys
import ray
from ray.cluster_utils import Cluster
from ray.data import DataContext
from dtd_runtime.cli.batch import main
# both engines up before the pairs go out: 4 quick SGM pairs could all reach the first actor while
# the second one is still starting (seen once in CI), which says nothing about --address
DataContext.get_current().wait_for_min_actors_s = 120
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2})
cluster.add_node(num_cpus=1)
cluster.wait_for_nodes()
code = main([*sys.argv[1:], "--address", cluster.address])
ray.shutdown()  # the driver leaves the cluster before its nodes go
cluster.shutdown()
sys.exit(code)
"""


def test_address_runs_on_an_existing_two_node_cluster(tmp_path, capsys):
    """--address: a running cluster of two nodes (on this machine, ray.cluster_utils) instead of a local one started
    by dtd-batch; the same bytes as dtd-infer, from two engines."""
    left, right = _pairs(tmp_path, n=4)
    opts = [*CALIB, "--backend", "sgm", "--num-disparities", "32", "--no-progress"]
    assert infer_main([str(left), str(right), *opts, "--out-dir", str(tmp_path / "infer")]) == 0
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-c", CLUSTER_RUN, str(left), str(right), *opts, "--out-dir",
                           str(tmp_path / "batch"), "--workers", "2", "--threads", "1"], env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert _digests(tmp_path / "batch") == _digests(tmp_path / "infer")
    assert "4 pairs done, 0 failed" in done.stdout
    assert len({r["worker"] for r in _manifest(tmp_path / "batch")}) == 2
