"""``rmtc-hil trajectory``: plan a minimum-time move, print it, optionally write a CSV."""

from __future__ import annotations

import argparse

import numpy as np

from rmtc_hil.app.output import print_json
from rmtc_hil.core.trajectory import plan
from rmtc_hil.errors import UsageError


def run(args: argparse.Namespace) -> int:
    """``rmtc-hil trajectory``: plan the move, print its switch and final times (or ``--json``), write
    ``--csv`` if asked; exit status 0. UsageError for a bad argument or an unwritable CSV."""
    if args.a < 0:
        raise UsageError(f"--a: expected a number >= 0 (a = c/H), got {args.a}")
    coulomb = 0.0 if args.coulomb is None else args.coulomb
    if not 0.0 <= coulomb < 1.0:
        raise UsageError(f"--coulomb: expected a normalised friction in [0, 1), got {coulomb}")
    traj = plan(args.a, args.b, args.distance, start=args.start, coulomb=coulomb)
    if args.csv:
        n = int(np.floor(traj.t_f / args.dt + 1e-9)) + 2
        if n > 10_000_000:
            raise UsageError(f"--dt: {args.dt} s gives {n} samples over t_f = {traj.t_f:.6g} s; use a larger --dt")
        t = np.arange(n) * args.dt
        y, v, acc = traj.sample(t)
        try:
            with open(args.csv, "w", encoding="utf-8") as fh:
                fh.write("t_s,y_m,v_mps,a_mps2\n")
                np.savetxt(fh, np.column_stack([t, y, v, acc]), delimiter=",", fmt="%.12g")
        except OSError as exc:
            raise UsageError(f"--csv: cannot write {args.csv}: {exc.strerror}") from None
    if args.json:
        print_json(traj.to_dict())
    else:
        print(
            f"t_s = {traj.t_s:.6f} s, t_f = {traj.t_f:.6f} s, v_s = {traj.v_s:.6f} m/s, "
            f"distance = {traj.distance:g} m (a = {traj.a:g}, b = {traj.b:g}, f_c = {traj.coulomb:g})"
        )
    return 0
