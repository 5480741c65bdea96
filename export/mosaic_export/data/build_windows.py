"""Builds the training and validation windows.

    python -m mosaic_export.data.build_windows --out export/.cache/windows [--sim-hours H]
        [--sim-trajectory-min M] [--foot-prob P] [--handling-prob P] [--vehicle-ride MODEL]
        [--sim-drone-wind MPS] [--foot-swing-share LO,HI] [--foot-pivot] [--no-real] [--data-root DIR]
        [--seed S]

Sources: every non-evaluation real recording in shared/data (loaders registry; the evaluation
sequences never enter) plus `--sim-hours` of simulated data per carrier (the only quadruped source),
cut into trajectories of `--sim-trajectory-min` minutes with seeds derived from `--seed` (disjoint
from the evaluation seeds). A fraction `--foot-prob` (default 0.33) of the simulated pedestrian
trajectories is foot-mounted (IMU on the shoe; sim.py `_foot`), one mode per trajectory, chosen
deterministically by trajectory index (`foot_mounted`: round(k p) of k trajectories, 2 of the 6 at
the defaults) rather than drawn, so the mix does not depend on luck and the other pedestrian
trajectories are the same as in a build without the option. `--handling-prob` makes that fraction
of the simulated hand-held walkers also stop and move the device by hand in place (sim.py
`handling_prob`, mode "handling"; body-worn and foot-mounted walkers are unchanged).
`--vehicle-ride` picks the simulated car's ride-vibration model (sim.py `VEHICLE_RIDES`; the
trajectories are the same under each).
`--sim-drone-wind` gives each simulated flight a constant wind of a speed drawn in [0, MPS] m/s
(sim.py `drone_wind_mps`; the same paths, default 0: calm as before).
`--foot-swing-share LO,HI` draws the share of the stride during which a simulated foot-mounted
walker's foot moves in [LO, HI] (sim.py `swing_bump_a`; default: the simulator's 0.41-0.46).
`--foot-pivot` makes those walkers' feet roll about the toe and the heel (sim.py `_foot` pivot).
Writes `train.npz` and `val.npz`
(imu_l0 (N,500,9) f32: acc m/s^2 and gyro rad/s in L0, up_imu unitless, see data/windows.py;
vel_l0 (N,500,3) f32, carrier (N,) int64 index into CARRIERS, weight (N,) f32, seq (N,) str,
start (N,) int64 window start sample) and `summary.json` (windows and hours per carrier and
source, `sim_foot_prob`, `sim_foot_swing_share`, `sim_foot_pivot`, `sim_handling_prob`,
`sim_vehicle_ride`, and each simulated trajectory's motion mode).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from .. import CARRIERS
from ..frames import IMU_UP_CHANNELS
from .convert_eval import EVAL_SIM_SEEDS
from .errors import DataError
from .loaders import list_recordings
from .resample import to_canonical
from .sim import VEHICLE_RIDES, check_foot_swing_share, simulate_sequence
from .windows import STRIDE, VAL_HEAD, VAL_TAIL, WINDOW, WindowCollector

DEFAULT_SEED = 20_240_001
DEFAULT_FOOT_PROB = 0.33
_SIM_MODE = re.compile(r"^Simulated \w+ \(([^)]*)\)")


def foot_mounted(index: int, foot_prob: float) -> bool:
    """Whether the index-th (0-based) simulated pedestrian trajectory is foot-mounted: trajectory i
    is when round((i + 1) p) > round(i p), so the first k trajectories hold round(k p) foot-mounted
    ones, spread evenly (p = 0.33: indices 1, 4, 7, 10, ...)."""
    if not 0.0 <= foot_prob <= 1.0:
        raise DataError(f"foot_prob must be within [0, 1], got {foot_prob}")
    return math.floor((index + 1) * foot_prob + 0.5) > math.floor(index * foot_prob + 0.5)


def sim_mode(seq) -> str:
    """The simulated motion mode ("foot", "handheld", "urban", ...) recorded in a simulated Sequence's notes."""
    m = _SIM_MODE.match(seq.notes or "")
    return m.group(1) if m else ""


def sim_plan(hours_per_carrier: float, trajectory_min: float, seed: int) -> list[tuple[str, int, float, float]]:
    """(carrier, seed, duration_s, static_s) of every simulated training trajectory."""
    if hours_per_carrier < 0 or trajectory_min <= 0:
        raise DataError("sim hours must be >= 0 and trajectory minutes > 0")
    plan = []
    total_s = hours_per_carrier * 3600.0
    per = trajectory_min * 60.0
    for ci, carrier in enumerate(CARRIERS):
        k = math.ceil(total_s / per - 1e-9) if total_s > 0 else 0
        for i in range(k):
            dur = min(per, total_s - i * per)
            if dur < 30.0:
                continue
            s = seed + 1000 * ci + i
            if s in EVAL_SIM_SEEDS.values():
                raise DataError(f"training seed {s} collides with an evaluation seed")
            plan.append((carrier, s, dur, 3.0 if i % 2 == 0 else 0.0))
    return plan


def build(out: Path, sim_hours: float, trajectory_min: float, use_real: bool, data_root, seed: int,
          log=print, foot_prob: float = DEFAULT_FOOT_PROB, vehicle_ride: str = VEHICLE_RIDES[0],
          drone_wind_mps: float = 0.0, handling_prob: float = 0.0,
          foot_swing_share: tuple[float, float] | None = None, foot_pivot: bool = False) -> dict:
    foot_mounted(0, foot_prob)  # validates foot_prob before any work
    if foot_swing_share is not None:
        foot_swing_share = check_foot_swing_share(foot_swing_share)
    if not 0.0 <= handling_prob <= 1.0:
        raise DataError(f"--handling-prob must be within [0, 1], got {handling_prob}")
    if vehicle_ride not in VEHICLE_RIDES:
        raise DataError(f"unknown vehicle ride model {vehicle_ride!r}; expected one of {VEHICLE_RIDES}")
    if not (math.isfinite(drone_wind_mps) and drone_wind_mps >= 0.0):
        raise DataError(f"--sim-drone-wind must be >= 0 m/s, got {drone_wind_mps}")
    coll = WindowCollector(WINDOW, STRIDE)
    stats = {"train": defaultdict(lambda: defaultdict(int)), "val": defaultdict(lambda: defaultdict(int))}
    hours = defaultdict(lambda: defaultdict(float))
    sources = []
    excluded = []
    if use_real:
        specs = list_recordings(data_root)
        excluded = sorted({s.rec_id for s in specs if s.is_eval})
        seqs_by_traj = defaultdict(list)
        for spec in specs:
            if spec.is_eval:
                continue
            t0 = time.perf_counter()
            try:
                seq = to_canonical(spec.load())
            except DataError as e:
                log(f"skip {spec.rec_id}: {e}")
                continue
            seqs_by_traj[spec.trajectory].append((spec, seq))
            log(f"loaded {spec.rec_id} ({seq.duration_s:.0f} s, {time.perf_counter() - t0:.1f} s)")
        for traj, items in seqs_by_traj.items():
            span = (min(int(s.t_ns[0]) for _, s in items), max(int(s.t_ns[-1]) for _, s in items))
            for spec, seq in items:
                src = spec.rec_id.split("_")[0]
                c = coll.add(seq, span)
                for split, k in c.items():
                    stats[split][seq.carrier][src] += k
                hours[seq.carrier][src] += seq.duration_s / 3600.0
                sources.append({"seq": seq.name, "carrier": seq.carrier, "trajectory": traj,
                                "duration_s": round(seq.duration_s, 2), "train": c["train"], "val": c["val"]})
    n_ped = 0
    for carrier, s, dur, static_s in sim_plan(sim_hours, trajectory_min, seed):
        t0 = time.perf_counter()
        kw = {}
        if carrier == "pedestrian":
            # one mode per trajectory: foot_prob 1 forces the foot-mounted mode, 0 leaves the
            # hand-held/body-worn draw exactly as without the option
            kw["foot_prob"] = 1.0 if foot_mounted(n_ped, foot_prob) else 0.0
            kw["handling_prob"] = handling_prob  # 0 draws nothing
            if foot_swing_share is not None and kw["foot_prob"] > 0.0:
                kw["foot_swing_share"] = foot_swing_share
            if foot_pivot and kw["foot_prob"] > 0.0:
                kw["foot_pivot"] = True
            n_ped += 1
        elif carrier == "vehicle":
            kw["vehicle_ride"] = vehicle_ride
        elif carrier == "drone" and drone_wind_mps > 0.0:
            kw["drone_wind_mps"] = drone_wind_mps
        seq = simulate_sequence(carrier, dur, s, static_s=static_s, **kw)  # named sim_<carrier>_<seed>
        mode = sim_mode(seq)
        c = coll.add(seq)
        for split, k in c.items():
            stats[split][carrier]["sim"] += k
        hours[carrier]["sim"] += seq.duration_s / 3600.0
        sources.append({"seq": seq.name, "carrier": carrier, "trajectory": seq.name, "mode": mode,
                        "duration_s": round(seq.duration_s, 2), "train": c["train"], "val": c["val"]})
        log(f"simulated {seq.name} ({mode}, {dur:.0f} s, {time.perf_counter() - t0:.1f} s)")
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "window": WINDOW, "channels": IMU_UP_CHANNELS,
        "stride": STRIDE, "margin": WINDOW, "val_head": VAL_HEAD, "val_tail": VAL_TAIL,
        "rate_hz": 200, "carriers": list(CARRIERS), "sim_hours_per_carrier": sim_hours,
        "sim_trajectory_min": trajectory_min, "sim_foot_prob": foot_prob,
        "sim_vehicle_ride": vehicle_ride, "sim_drone_wind_mps": drone_wind_mps,
        "sim_handling_prob": handling_prob, "seed": seed, "real_data": use_real,
        "sim_foot_swing_share": list(foot_swing_share) if foot_swing_share is not None else None,
        "sim_foot_pivot": foot_pivot,
        "excluded_eval_recordings": excluded,
    }
    for split in ("train", "val"):
        ws = coll.finish(split)
        np.savez(out / f"{split}.npz", imu_l0=ws.imu_l0, vel_l0=ws.vel_l0, carrier=ws.carrier,
                 weight=ws.weight, seq=ws.seq, start=ws.start)
        per_carrier = {}
        for ci, name in enumerate(CARRIERS):
            mask = ws.carrier == ci
            per_carrier[name] = {
                "windows": int(mask.sum()),
                "by_source": dict(stats[split][name]),
                "weight": float(ws.weight[mask][0]) if mask.any() else None,
            }
        summary[split] = {"windows": ws.n, "per_carrier": per_carrier}
        log(f"{split}: {ws.n} windows " + ", ".join(f"{k} {v['windows']}" for k, v in per_carrier.items()))
    summary["hours"] = {c: {k: round(v, 4) for k, v in d.items()} for c, d in hours.items()}
    summary["hours_total"] = round(sum(sum(d.values()) for d in hours.values()), 4)
    summary["sources"] = sources
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder (export/.cache/windows)")
    ap.add_argument("--sim-hours", type=float, default=1.0, help="simulated hours per carrier (default 1)")
    ap.add_argument("--sim-trajectory-min", type=float, default=10.0, help="minutes per simulated trajectory")
    ap.add_argument("--foot-prob", type=float, default=DEFAULT_FOOT_PROB,
                    help="fraction of the simulated pedestrian trajectories that are foot-mounted "
                         f"(default {DEFAULT_FOOT_PROB}; 0 = none)")
    ap.add_argument("--vehicle-ride", choices=VEHICLE_RIDES, default=VEHICLE_RIDES[0],
                    help=f"ride-vibration model of the simulated car (default {VEHICLE_RIDES[0]})")
    ap.add_argument("--sim-drone-wind", type=float, default=0.0, metavar="MPS",
                    help="simulated flights get a constant wind of a speed drawn in [0, MPS] m/s (default 0: calm)")
    ap.add_argument("--handling-prob", type=float, default=0.0, metavar="P",
                    help="probability that a simulated hand-held walker also stops and moves the device by hand "
                         "in place (sim.py handling_prob; default 0: none)")
    ap.add_argument("--foot-swing-share", default=None, metavar="LO,HI",
                    help="range of the share of a stride during which a simulated foot-mounted walker's foot "
                         "moves (sim.py swing_bump_a; default: the simulator's own draw, 0.41-0.46)")
    ap.add_argument("--foot-pivot", action="store_true",
                    help="simulated feet roll about the toe and the heel instead of turning about the IMU "
                         "(sim.py _foot pivot; default: off)")
    ap.add_argument("--no-real", action="store_true", help="simulation only")
    ap.add_argument("--data-root", default=None, help="shared data folder (default $MOSAIC_DATA_ROOT, else shared/data beside the checkout)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = ap.parse_args(argv)
    try:
        share = None
        if args.foot_swing_share is not None:
            try:
                lo, hi = (float(v) for v in args.foot_swing_share.split(","))
            except ValueError:
                raise DataError(f"--foot-swing-share must be LO,HI (two numbers), got {args.foot_swing_share!r}") from None
            share = (lo, hi)
        build(Path(args.out), args.sim_hours, args.sim_trajectory_min, not args.no_real, args.data_root, args.seed,
              foot_prob=args.foot_prob, vehicle_ride=args.vehicle_ride, drone_wind_mps=args.sim_drone_wind,
              handling_prob=args.handling_prob, foot_swing_share=share, foot_pivot=args.foot_pivot)
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
