"""Reading speed: ``open_flight`` against raw decoding of the same file, in the same run.

The baseline iterates every message of the file with the libraries' own readers and fully
deserializes it (rosbags' typestore for ``.bag``/ROS2 bags/``.mcap``; for bare ``.mcap`` also
``mcap-ros2-support``'s decoder). ``open_flight`` must reach at least 0.5x of the baseline's
speed (ratio = baseline time / open_flight time; above 1 means faster than raw decoding).

Logs: the real logs of ``../shared/data/real`` plus a synthetic 120 s flight (1081-beam scans at
10 Hz, IMU at 100 Hz, height and truth at 20 Hz) written as ROS1 bag, ROS2 sqlite3 and bare
MCAP. Usage::

    .venv/bin/python -m bench.bench_read [--repeat 5] [--scans 1200] [--json bench/results/read.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from mapreview.logs import open_flight

ROOT = Path(__file__).resolve().parents[1]

REAL = ROOT.parent / "shared" / "data" / "real"
REAL_LOGS = ["datmo_parallel.bag", "cartographer_backpack_2d_tiny.bag", "scan_tools_demo.bag"]


def _size(path: Path) -> int:
    return (
        sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
        if path.is_dir()
        else path.stat().st_size
    )


def raw_rosbags(path: Path) -> int:
    """Every message deserialized with rosbags' AnyReader (the library's normal use)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    n = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, _t, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return n


def raw_mcap_ros2(path: Path) -> int:
    """Every message decoded by mcap's reader with mcap-ros2-support's decoder."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = 0
    with path.open("rb") as f:
        for _item in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            n += 1
    return n


def _best(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def synthetic(folder: Path, scans: int) -> list[Path]:
    from tests.synthetic.logs import make_messages, write_log

    rows, _ = make_messages(seed=0, n_scans=scans, beams=1081)
    out = []
    for fmt, name in (
        ("bag", "synthetic.bag"),
        ("db3", "synthetic_db3"),
        ("ros2mcap", "synthetic_ros2mcap"),
        ("mcap", "synthetic.mcap"),
    ):
        out.append(write_log(folder / name, fmt, rows))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--scans", type=int, default=1200, help="scans of the synthetic flight (10 Hz)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)

    results = []
    with tempfile.TemporaryDirectory() as tmp:
        logs = [REAL / n for n in REAL_LOGS if (REAL / n).exists()]
        print(f"writing the synthetic flight ({args.scans} scans) ...", file=sys.stderr)
        logs += synthetic(Path(tmp), args.scans)
        header = (
            f"{'log':<36} {'MB':>6} {'msgs':>7} | {'raw msg/s':>10} {'raw MB/s':>8} | "
            f"{'read msg/s':>10} {'read MB/s':>9} | {'ratio':>6}"
        )
        print(header)
        print("-" * len(header))
        for path in logs:
            size = _size(path)
            # interleaved, best of each: the machine is shared, so both see the same load
            t_raw = t_read = float("inf")
            for _ in range(args.repeat):
                t, n = _best(lambda p=path: raw_rosbags(p), 1)
                t_raw = min(t_raw, t)
                t, flight = _best(lambda p=path: open_flight(p), 1)
                t_read = min(t_read, t)
            row = {
                "log": path.name,
                "size_mb": size / 1e6,
                "messages": n,
                "raw_s": t_raw,
                "raw_msgs_per_s": n / t_raw,
                "raw_mb_per_s": size / 1e6 / t_raw,
                "read_s": t_read,
                "read_msgs_per_s": n / t_read,
                "read_mb_per_s": size / 1e6 / t_read,
                "ratio": t_raw / t_read,
                "scans": len(flight.scan),
                "beams": flight.scan.geometry.n_beams,
            }
            if path.suffix == ".mcap":
                t_m, _ = _best(lambda p=path: raw_mcap_ros2(p), 1)
                row["raw_mcap_ros2_s"] = t_m
                row["ratio_vs_mcap_ros2"] = t_m / t_read
            results.append(row)
            print(
                f"{path.name:<36} {row['size_mb']:6.2f} {n:7d} | {row['raw_msgs_per_s']:10.0f} "
                f"{row['raw_mb_per_s']:8.1f} | {row['read_msgs_per_s']:10.0f} {row['read_mb_per_s']:9.1f} | "
                f"{row['ratio']:5.2f}x"
                + (
                    f"  (mcap-ros2 decoder: {row['ratio_vs_mcap_ros2']:.1f}x)"
                    if "ratio_vs_mcap_ros2" in row
                    else ""
                )
            )
    worst = min(r["ratio"] for r in results)
    print(
        f"\nworst ratio open_flight / raw rosbags decode: {worst:.2f}x (target >= 0.5x): "
        f"{'PASS' if worst >= 0.5 else 'BELOW TARGET'}"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
