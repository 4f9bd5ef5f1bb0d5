"""process_bag in parts (dtd_runtime.ros.parts, dtd-batch's split of a bag): the parts run in any order, on
any engine, and the merge gives process_bag's bag byte for byte, with its summary, skips included."""

from __future__ import annotations

import hashlib
import random
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from dtd_runtime.errors import DTDError, UsageError  # noqa: E402
from dtd_runtime.ros import process_bag  # noqa: E402
from dtd_runtime.ros.parts import merge_parts, plan_parts, run_part  # noqa: E402
from dtd_runtime.sgm import SGMParams  # noqa: E402
from dtd_runtime.stereo import StereoDepth  # noqa: E402
from dtd_testing import synthetic  # noqa: E402
from dtd_testing.bags import (LEFT, MS, RIGHT, camera_infos, image_msg, scaled_rig, stereo_messages,  # noqa: E402
                              write_bag)

T0 = 1_700_000_000 * 1_000_000_000


@pytest.fixture(scope="module")
def views():
    rig = scaled_rig(160, 120)
    left, right = synthetic.render_pair(rig)
    return rig, left, right


def engine() -> StereoDepth:
    return StereoDepth(backend="sgm", sgm_params=SGMParams(num_disparities=32), color_order="rgb")


def digests(path: Path) -> dict[str, str]:
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def awkward_bag(tmp_path: Path, kind: str, views) -> Path:
    """Nine left frames: a right frame late, one missing, a short left image, an undecodable right message,
    a camera_info change for one frame."""
    rig, left, right = views
    stamps = [T0 + i * 100 * MS for i in range(9)]
    rights = [s + (3 * MS if i == 2 else 0) for i, s in enumerate(stamps) if i != 5]
    msgs = stereo_messages(left, right, camera_infos(rig), rig.size, stamps, rights, info_scale={7: 1.05})
    short = image_msg(left, "mono8", stamps[3], data=np.zeros(100, np.uint8))
    msgs = [(topic, short if topic == LEFT and t == stamps[3] else m, t) for topic, m, t in msgs]
    msgs.append((RIGHT, ("sensor_msgs/msg/Image", b"\x00\x01\x00\x00garbage"), T0 + 950 * MS))
    return write_bag(tmp_path / "in", kind, sorted(msgs, key=lambda m: m[2]))


@pytest.mark.parametrize("kind,copy_input,part_pairs", [("ros1", False, 1), ("ros1", True, 3), ("mcap", True, 2),
                                                        ("sqlite3", False, 4), ("mcap", False, None)])
def test_the_parts_in_any_order_give_process_bags_bag_and_summary(tmp_path, views, kind, copy_input, part_pairs):
    bag = awkward_bag(tmp_path, kind, views)
    name = "out.bag" if kind == "ros1" else "out"
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    ref = process_bag(bag, tmp_path / "a" / name, engine(), LEFT, RIGHT, copy_input=copy_input, progress=False)
    parts = plan_parts(bag, tmp_path / "b" / name, LEFT, RIGHT, copy_input=copy_input, part_pairs=part_pairs, spread=3)
    n = len(parts.parts)
    assert n == (-(-8 // part_pairs) if part_pairs else 3)  # 8 pairs (the left frame without a right is unmatched)
    assert sorted(i for p in parts.parts for i in p.lefts) == [0, 1, 2, 3, 4, 6, 7, 8]
    order = list(range(n))
    random.Random(n).shuffle(order)
    engines = [engine(), engine()]
    results = [run_part(parts, k, engines[k % 2], f"w{k % 2}") for k in order]
    assert sum(r.pairs_done + r.skipped for r in results) == 8
    summary, rows = merge_parts(parts)
    assert digests(tmp_path / "b" / name) == digests(tmp_path / "a" / name)
    assert (summary.pairs_done, summary.skipped, summary.messages_written, summary.unmatched_left,
            summary.unmatched_right) == (ref.pairs_done, ref.skipped, ref.messages_written, ref.unmatched_left,
                                          ref.unmatched_right)
    assert ref.pairs_done == 6 and len(ref.skipped) == 3  # the short image, the info change; the garbage frame
    assert [r["left"] for r in rows] == [0, 1, 2, 3, 4, 6, 7, 8]
    assert {r["worker"] for r in rows} == ({"w0", "w1"} if n > 1 else {"w0"})  # as the caller names it
    assert [r.worker for r in results] == [f"w{k % 2}" for k in order]
    assert [r["status"] for r in rows] == ["done"] * 3 + ["failed"] + ["done"] * 2 + ["failed", "done"]
    assert not Path(parts.parts_dir).exists()


def test_a_missing_or_foreign_part_file_fails_the_merge_and_writes_nothing(tmp_path, views):
    bag = awkward_bag(tmp_path, "mcap", views)
    parts = plan_parts(bag, tmp_path / "out", LEFT, RIGHT, part_pairs=4)
    run_part(parts, 0, engine())
    with pytest.raises(Exception, match="part file"):
        merge_parts(parts)  # part 1 never ran
    run_part(parts, 1, engine())
    parts.part_file(0).write_bytes(parts.part_file(1).read_bytes())  # pairs of another range
    with pytest.raises(Exception, match="do not match the bag's pairs"):
        merge_parts(parts)
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.*.tmp"))


def test_plan_parts_checks_like_process_bag(tmp_path, views):
    bag = awkward_bag(tmp_path, "ros1", views)
    with pytest.raises(UsageError, match="pairs per bag part"):
        plan_parts(bag, tmp_path / "o.bag", LEFT, RIGHT, part_pairs=0)
    for args in ((tmp_path / "o.bag", "/stereo/nope/image_raw", RIGHT), (tmp_path / "o", LEFT, RIGHT),
                 (tmp_path / "no" / "o.bag", LEFT, RIGHT)):
        with pytest.raises(DTDError) as theirs:
            process_bag(bag, args[0], engine(), *args[1:])
        with pytest.raises(type(theirs.value), match=re.escape(str(theirs.value))):
            plan_parts(bag, *args)
