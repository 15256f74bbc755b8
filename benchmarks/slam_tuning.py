"""Gradient tuning of the SLAM front end on one log's relations, evaluated on another log.

    python benchmarks/slam_tuning.py                 # fit on raw FR079, evaluate on raw Intel
    python benchmarks/slam_tuning.py --steps 4 --train-scans 200 --eval-scans 500   # a smoke run

The front end (correlative scan-to-local-map matching with the wheel-odometry prior, one
``lax.scan`` over the scans) has four continuous parameters: the likelihood field's smoothing
``sigma`` and squashing ``gain`` and the motion prior's weights. The loss is the mean squared
relations error (translation m^2 + rotation rad^2) of the front-end poses over the Freiburg
relations inside the first ``--train-scans`` scans of FR079; its gradient is taken in forward mode
(four tangents) through the whole scan, and optax Adam fits the log-parameters. The hand-set
defaults (``CorrelativeParams.default``) and the fitted values are then both scored, front end
alone (no loops), on the relations of the first ``--eval-scans`` scans of Intel, another building
and another robot.

No anchor runs here: the question is whether tuning by gradient beats the hand-set defaults, so the
last JSON line's ``ratio`` is tuned / default Intel relations error (below 1: tuning helped).
"""

from __future__ import annotations

import argparse
import json
import time

NAMES = ("sigma", "gain", "prior_translation", "prior_rotation")


def _prepare(name, scans):
    import numpy as np

    from jaxslam.data import data_path
    from jaxslam.io.carmen import read_carmen, scans_to_points
    from jaxslam.io.relations import read_relations
    from jaxslam.pipelines.slam import SlamConfig, frontend_config

    log = read_carmen(data_path("lidar", "radish", f"{name}.clf.bz2"), max_scans=scans)
    rel = read_relations(data_path("lidar", "relations", f"{name}.relations"))
    cfg = SlamConfig()
    pts, mask = scans_to_points(log, max_range=cfg.max_range, min_range=cfg.min_range)
    # relation stamps equal the log's FLASER stamps: their scan indices (within 1 ms)
    order = np.argsort(log.timestamps, kind="stable")
    st = log.timestamps[order]

    def index(t):
        k = np.clip(np.searchsorted(st, t), 0, len(st) - 1)
        k = np.where((k > 0) & (np.abs(st[k - 1] - t) < np.abs(st[k] - t)), k - 1, k)
        return order[k], np.abs(st[k] - t) < 1e-3

    i1, ok1 = index(rel.t1)
    i2, ok2 = index(rel.t2)
    keep = ok1 & ok2
    fcfg = frontend_config(cfg, log.ranges.shape[1])
    return dict(
        points=pts, mask=mask, odom=log.odom, i1=i1[keep], i2=i2[keep], delta=rel.delta[keep],
        fcfg=fcfg, stamps=log.timestamps, log=log, rel=rel,
    )  # fmt: skip


def _loss_fn(d):
    import jax
    import jax.numpy as jnp

    from jaxslam.pipelines import _slam_frontend as frontend
    from jaxslam.registration.correlative import CorrelativeParams

    X = frontend.FrontEndInputs(
        jnp.asarray(d["points"]), jnp.asarray(d["mask"]), jnp.asarray(d["odom"])
    )
    base = CorrelativeParams.default(jnp.float64)
    i1, i2, delta = jnp.asarray(d["i1"]), jnp.asarray(d["i2"]), jnp.asarray(d["delta"])
    cfg = d["fcfg"]

    def poses(theta):
        p = base._replace(**{k: jnp.exp(theta[i]) for i, k in enumerate(NAMES)})
        return frontend.run_sequence(X, p, cfg).pose

    def loss(theta):
        est = poses(theta)
        rel = jax.vmap(frontend._between)(est[i1], est[i2])
        e = jax.vmap(frontend._between)(delta, rel)  # delta^-1 * (x1^-1 x2)
        return jnp.mean(e[:, 0] ** 2 + e[:, 1] ** 2 + e[:, 2] ** 2)

    return loss, jax.jit(poses)


def _score(d, poses):
    import numpy as np

    from jaxslam.pipelines.slam_metrics import relations_error

    span = (d["rel"].t1 >= d["stamps"].min()) & (d["rel"].t2 <= d["stamps"].max())
    r = relations_error(
        d["stamps"], np.asarray(poses), d["rel"].t1[span], d["rel"].t2[span], d["rel"].delta[span]
    )
    return r.translation_mean, r.rotation_mean, int(span.sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", default="fr079")
    ap.add_argument("--eval", default="intel")
    ap.add_argument("--train-scans", type=int, default=400)
    ap.add_argument("--eval-scans", type=int, default=1500)
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--learning-rate", type=float, default=0.1)
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import optax

    from jaxslam.registration.correlative import CorrelativeParams

    train = _prepare(args.train, args.train_scans)
    loss, train_poses = _loss_fn(train)
    vg = jax.jit(lambda th: (loss(th), jax.jacfwd(loss)(th)))
    base = CorrelativeParams.default(jnp.float64)
    theta = jnp.log(jnp.asarray([float(getattr(base, k)) for k in NAMES]))
    theta0 = theta
    opt = optax.adam(args.learning_rate)
    state = opt.init(theta)
    t0 = time.perf_counter()
    hist = []
    best = (np.inf, theta)
    for k in range(args.steps):
        val, g = vg(theta)
        hist.append(float(val))
        if float(val) < best[0]:
            best = (float(val), theta)
        print(
            f"step {k}: loss {float(val):.3e}, params {np.exp(np.asarray(theta)).round(4).tolist()}",
            flush=True,
        )
        upd, state = opt.update(g, state)
        theta = optax.apply_updates(theta, upd)
    fit_s = time.perf_counter() - t0
    tuned = best[1]

    ev = _prepare(args.eval, args.eval_scans)
    _, eval_poses = _loss_fn(ev)
    rows = []
    for label, th in (("hand-set", theta0), ("tuned", tuned)):
        tr = _score(train, train_poses(th))
        te = _score(ev, eval_poses(th))
        rows.append((label, np.exp(np.asarray(th)), tr, te))
    print(f"fit: {args.steps} Adam steps on {args.train} (first {args.train_scans} scans, "
          f"{len(train['i1'])} relations) in {fit_s:.0f} s; loss {hist[0]:.3e} -> {best[0]:.3e}")  # fmt: skip
    print("| params | " + " | ".join(NAMES) + f" | {args.train} trans m | {args.train} rot deg "
          f"| {args.eval} trans m | {args.eval} rot deg | {args.eval} relations |")  # fmt: skip
    print("|" + "---|" * (len(NAMES) + 6))
    for label, p, tr, te in rows:
        print(f"| {label} | " + " | ".join(f"{v:.4g}" for v in p)
              + f" | {tr[0]:.4f} | {tr[1]:.3f} | {te[0]:.4f} | {te[1]:.3f} | {te[2]} |")  # fmt: skip
    d, t = rows[0][3], rows[1][3]
    print(json.dumps({
        "benchmark": "slam_tuning", "metric": f"{args.eval}_frontend_relations_trans_m",
        "ours": t[0], "anchor": d[0], "anchor_name": "hand-set defaults (same front end)",
        "ratio": t[0] / d[0], "higher_is_better": False,
        "rot_deg_tuned": t[1], "rot_deg_default": d[1], "train_log": args.train,
        "train_scans": args.train_scans, "eval_scans": args.eval_scans, "steps": args.steps,
        "tuned": dict(zip(NAMES, rows[1][1].tolist(), strict=True)),
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
