"""The C program tests/c/replay_csv.c again, through the Python binding (capi/python/mosaic_edge.py):
streams a canonical imu.csv (with the adapter ADAPTER when given), writes the poses as TUM lines in
the format of `mosaic replay`'s trajectory.tum, prints the status JSON on stdout and the counts on
stderr. Also checks that a missing bundle, an unknown carrier and the adaptation flags and anchor
settings (without online adaptation, a negative tolerance) raise MosaicError with the reason,
that a sample of the wrong length raises ValueError, and that a closed pipeline raises. Used by
capi/tests/c_abi.rs.

usage: replay_csv.py LIB BUNDLE_DIR CARRIER IMU_CSV OUT_TUM [ADAPTER]
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "python"))
from mosaic_edge import ADAPT_ANCHOR_PER_CARRIER, ADAPT_NO_ANCHORS, MosaicError, Pipeline, load, version  # noqa: E402


def refused(says: str, **kw) -> bool:
    try:
        Pipeline(**kw)
    except MosaicError as e:
        return says in str(e)
    return False


def main() -> int:
    lib_path, bundle, carrier, csv, out_tum = sys.argv[1:6]
    adapter = sys.argv[6] if len(sys.argv) > 6 else None
    lib = load(lib_path)
    samples = poses = 0
    with Pipeline(bundle, carrier, adapter_path=adapter, lib=lib) as p, open(csv) as f, open(out_tum, "w") as out:
        if p.last_window() is not None:
            print("a window before any sample", file=sys.stderr)
            return 3
        if p.odom_from_world() != ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)):
            print(f"the odometry frame is not the world frame before any sample: {p.odom_from_world()}", file=sys.stderr)
            return 3
        next(f)  # the header
        for line in f:
            c = line.rstrip("\n").split(",")
            pose = p.push(int(c[0]), [float(x) for x in c[1:4]], [float(x) for x in c[4:7]])
            if pose is not None:
                q, pos = pose.q_wb_wxyz, pose.p_w_m
                out.write("%.9f %.9f %.9f %.9f %.9f %.9f %.9f %.9f\n"
                          % (pose.t_ns * 1e-9, pos[0], pos[1], pos[2], q[1], q[2], q[3], q[0]))
                poses += 1
            samples += 1
        status = p.status()
        if status["version"] != version(lib):
            print(f"the status's version {status['version']} is not {version(lib)}", file=sys.stderr)
            return 3
        t, q = p.odom_from_world()
        if t == (0.0, 0.0, 0.0) or abs(sum(x * x for x in q) - 1.0) > 1e-9:
            print(f"the odometry frame after the updates: {t} {q}", file=sys.stderr)
            return 3
        w = p.last_window()
        if w is None or w.windows != status["counters"]["windows"]:
            print("last_window does not match the status", file=sys.stderr)
            return 3
        try:
            p.push(0, [0.0, 0.0], [0.0, 0.0, 0.0])
            print("a 2-value sample was taken", file=sys.stderr)
            return 3
        except ValueError:
            pass
        print(json.dumps(status))
    with Pipeline(bundle, carrier, lib=lib) as plain:
        try:
            plain.adapt_final_rounds(1)
            print("final rounds without online adaptation were taken", file=sys.stderr)
            return 3
        except MosaicError as e:
            if "no online adaptation" not in str(e):
                print(f"final rounds without online adaptation: {e}", file=sys.stderr)
                return 3
    try:
        p.push(0, [0.0] * 3, [0.0] * 3)
        print("a closed pipeline took a sample", file=sys.stderr)
        return 3
    except MosaicError:
        pass
    if not refused("nonexistent-bundle", bundle_dir="/nonexistent-bundle", carrier=carrier, lib=lib) or \
            not refused("unknown carrier", bundle_dir=bundle, carrier="submarine", lib=lib) or \
            not refused("MOSAIC_ADAPT_NO_ANCHORS is a setting", bundle_dir=bundle, carrier=carrier,
                        flags=ADAPT_NO_ANCHORS, lib=lib) or \
            not refused("MOSAIC_ADAPT_ANCHOR_PER_CARRIER is a setting", bundle_dir=bundle, carrier=carrier,
                        flags=ADAPT_ANCHOR_PER_CARRIER, lib=lib) or \
            not refused("adapt_anchor_every is a setting of online adaptation", bundle_dir=bundle,
                        carrier=carrier, adapt_anchor_every=0, lib=lib) or \
            not refused("adapt_anchor_tolerance -1", bundle_dir=bundle, carrier=carrier,
                        adapt_checkpoint="/tmp/mosaic-py-unused.ckpt", adapt_anchor_tolerance=-1.0, lib=lib):
        print("a bad option was not refused with its reason", file=sys.stderr)
        return 3
    print(f"{samples} samples, {poses} poses", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
