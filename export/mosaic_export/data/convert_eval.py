"""Regenerates the committed evaluation sequences `data/eval/<name>/` (deterministic).

    python -m mosaic_export.data.convert_eval --out data/eval [--only NAME ...] [--data-root DIR]
    python -m mosaic_export.data.convert_eval --set tune --out out/tune
    python -m mosaic_export.data.convert_eval --set train --out out/train-recordings

`--set tune` writes the filter-tuning suite instead: training recordings (never evaluation ones)
and simulated sequences with their own seeds, used to choose filter settings such as the gate
policy without looking at the evaluation sequences. The network has seen the training part of
each recording, so its errors there are smaller than on unseen data.

`--set train` writes every recording that may be trained on (all but the evaluation split), one
sequence per IMU, named as in the training windows (`ansfl_h10`, `ansfl_h10_imu2`, ...,
`broad_trial02`): the sequences `mosaic adapt --seq` takes to adapt on a recorded domain.

Real sequences come from shared/data through the loaders; the simulated ones from
`mosaic_export.data.sim` with fixed seeds. Running it twice gives byte-identical files.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .canonical import Sequence, write_sequence
from .errors import DataError
from .loaders import data_root, list_recordings, load_ansfl, load_broad, load_comma, load_euroc, load_gaitmap
from .resample import ANTI_ALIAS_HZ, RawRecording, to_canonical


def conversion_text(raw: RawRecording, extra: str = "") -> str:
    """Human-readable description of how a RawRecording became the canonical sequence."""
    rate = raw.imu_rate_hz
    imu = (f"IMU {rate:.1f} Hz -> 200 Hz by linear interpolation"
           + (f" after a zero-phase 4th-order Butterworth low-pass at {ANTI_ALIAS_HZ:.0f} Hz" if rate > 202 else ""))
    if raw.v_w_mps is None:
        gt = (f"position and velocity from a cubic smoothing spline (cut-off {raw.pos_cutoff_hz:g} Hz) "
              f"through the ground-truth positions; attitude by slerp")
    else:
        gt = "position and the source's velocity by cubic-spline interpolation; attitude by slerp"
    text = f"mosaic_export.data.convert_eval: {imu}; {gt}."
    return text + (" " + extra if extra else "")


def _real(loader: Callable[[], RawRecording], name: str, extra: str = "",
          window: Callable[[RawRecording], tuple[float | None, float | None]] | None = None) -> Callable[[], Sequence]:
    def build() -> Sequence:
        raw = loader()
        t0, t1 = window(raw) if window else (None, None)
        raw.source = dict(raw.source)
        cut = "" if t0 is None else f"Trimmed to t = {t0:.2f} .. {t1:.2f} s of the recording. "
        raw.source["conversion"] = conversion_text(raw, (cut + extra).strip())
        return to_canonical(raw, t_start_s=t0, t_end_s=t1, name=name)
    return build


def _broad_window(raw: RawRecording) -> tuple[float, float]:
    """Movement phase of a BROAD trial with 5 s of rest before (static start) and 3 s after."""
    mv = raw.facts.get("movement_s")
    if mv is None:
        raise DataError(f"{raw.name}: no movement phase marked")
    return max(0.0, mv[0] - 5.0), mv[1] + 3.0


def _sim(carrier: str, seed: int, duration_s: float, name: str, **kw) -> Callable[[], Sequence]:
    def build() -> Sequence:
        from .sim import simulate_sequence  # noqa: PLC0415 (only needed for simulated sequences)

        return simulate_sequence(carrier, duration_s=duration_s, seed=seed, name=name, **kw)
    return build


@dataclass(frozen=True)
class EvalItem:
    name: str
    build: Callable[[], Sequence]


def _ansfl_item(kind: str, num: int, root) -> EvalItem:
    """An ANSFL flight with its first DOT IMU, named `ansfl_<kind><num>`."""
    name = f"ansfl_{kind}{num}"
    return EvalItem(name, _real(lambda: load_ansfl(kind, num, 1, root), name, "IMU_1 of the four DOTs."))


def _broad_item(trial: int, root) -> EvalItem:
    """A BROAD trial's movement phase, named `broad_trial<NN>`."""
    name = f"broad_trial{trial:02d}"
    return EvalItem(name, _real(lambda: load_broad(trial, root), name, window=_broad_window))


EVAL_SIM_SEEDS = {"quadruped": 910_001, "vehicle": 910_002, "pedestrian": 910_003, "drone": 910_004}
"""Seeds of the simulated evaluation sequences (training simulation uses other seeds)."""


def eval_items(root=None) -> list[EvalItem]:
    """The evaluation sequences in generation order (EuRoC first)."""
    items = [EvalItem("euroc_V1_01_easy", _real(lambda: load_euroc(root), "euroc_V1_01_easy"))]
    items += [_ansfl_item(kind, num, root) for kind, num in
              (("h", 13), ("h", 14), ("h", 15), ("v", 12), ("v", 13), ("v", 14))]
    items.append(EvalItem("comma2k19_example1", _real(lambda: load_comma(root), "comma2k19_example1")))
    for foot in ("left", "right"):
        name = f"gaitmap_walk_{foot}"
        items.append(EvalItem(name, _real(lambda f=foot: load_gaitmap(f, root), name)))
    items.append(_broad_item(15, root))
    items.append(EvalItem("sim_quadruped_eval", _sim("quadruped", EVAL_SIM_SEEDS["quadruped"], 150.0,
                                                     "sim_quadruped_eval")))
    for carrier in ("vehicle", "pedestrian", "drone"):
        name = f"sim_{carrier}_eval"
        items.append(EvalItem(name, _sim(carrier, EVAL_SIM_SEEDS[carrier], 40.0, name)))
    return items


TUNE_SIM_SEEDS = {"quadruped": 920_001, "vehicle": 920_002, "pedestrian": 920_003, "drone": 920_004,
                  "pedestrian_foot": 920_005}
"""Seeds of the simulated filter-tuning sequences (neither training nor evaluation seeds)."""


def tune_items(root=None) -> list[EvalItem]:
    """The filter-tuning suite: training flights and trials, and simulation with tuning seeds."""
    items = [_ansfl_item(kind, num, root) for kind, num in (("h", 3), ("h", 7), ("h", 11), ("v", 4), ("v", 9))]
    items += [_broad_item(trial, root) for trial in (2, 7, 10)]
    for carrier in ("vehicle", "pedestrian", "quadruped", "drone"):
        name = f"sim_{carrier}_tune"
        items.append(EvalItem(name, _sim(carrier, TUNE_SIM_SEEDS[carrier], 60.0, name)))
    # A simulated foot-mounted walker (as 2 of the 6 simulated training walkers are): the only
    # foot-mounted recording is an evaluation one, and the zero-velocity updates need a foot to
    # be tuned on.
    items.append(EvalItem("sim_pedestrian_foot_tune",
                          _sim("pedestrian", TUNE_SIM_SEEDS["pedestrian_foot"], 60.0, "sim_pedestrian_foot_tune",
                               foot_prob=1.0)))
    return items


def train_items(root=None) -> list[EvalItem]:
    """Every trainable recording (`list_recordings` without the evaluation split), each IMU its own
    sequence under its recording id; BROAD trials cut to their movement phase as in the other sets."""
    items = []
    for spec in list_recordings(root):
        if spec.is_eval:
            continue
        if spec.rec_id.startswith("broad_trial"):
            items.append(EvalItem(spec.rec_id, _real(spec.load, spec.rec_id, window=_broad_window)))
        else:
            imu = spec.rec_id.rsplit("_imu", 1)[1] if "_imu" in spec.rec_id else "1"
            extra = f"IMU_{imu} of the four DOTs." if spec.rec_id.startswith("ansfl_") else ""
            items.append(EvalItem(spec.rec_id, _real(spec.load, spec.rec_id, extra)))
    return items


SETS = {"eval": eval_items, "tune": tune_items, "train": train_items}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder (data/eval)")
    ap.add_argument("--set", choices=tuple(SETS), default="eval",
                    help="eval: the evaluation sequences (default); tune: the filter-tuning suite; "
                         "train: every recording that may be trained on")
    ap.add_argument("--only", nargs="*", default=None, help="names to (re)generate; default all")
    ap.add_argument("--data-root", default=None, help="shared data folder (default $MOSAIC_DATA_ROOT, else shared/data beside the checkout)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    items = SETS[args.set](args.data_root)
    if not items:
        print(f"error: no recordings found under {data_root(args.data_root)} (set {args.set!r})", file=sys.stderr)
        return 1
    known = {it.name for it in items}
    if args.only:
        unknown = sorted(set(args.only) - known)
        if unknown:
            print(f"error: unknown sequence(s) {unknown}; known: {sorted(known)}", file=sys.stderr)
            return 2
        items = [it for it in items if it.name in set(args.only)]
    for it in items:
        t0 = time.perf_counter()
        try:
            seq = it.build()
        except DataError as e:
            print(f"error: {it.name}: {e}", file=sys.stderr)
            return 1
        write_sequence(seq, out / it.name)
        path = seq.path_length_m
        print(f"{it.name}: {seq.carrier}, {seq.n} samples, {seq.duration_s:.1f} s, "
              f"path {path:.1f} m, init {seq.init} ({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
