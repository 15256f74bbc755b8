"""``jaxslam pgo FILE``: optimise a g2o/TORO pose graph, write the result, a PNG and summary.json."""

from __future__ import annotations

__all__ = ["register", "run"]

# (relative, absolute) decrease below which a step ends the solve
_TOLERANCES = {"gtsam": (1e-5, 1e-5), "tight": (1e-10, 1e-12)}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "pgo",
        help="pose-graph optimisation of a g2o/TORO file (JAX or GTSAM backend)",
        description="Optimise a pose graph; writes optimized.g2o, before_after.png, summary.json. "
        "Timings in summary.json mean the same for both backends: time_s (= solve_s) is the "
        "wall time of one cold solve (JAX: the compiled solver's call with the symbolic-factorisation "
        "cache cleared; "
        "GTSAM: optimiser construction and optimize()), excluding file loading; prepare_s is the "
        "one-off set-up before it (JAX: jit compilation; GTSAM: conversion to a "
        "NonlinearFactorGraph); load_s is reading the file; total_s is load + prepare + solve.",
        epilog="Exit status: 0 converged (the stopping rule was met); 1 the solver stopped at "
        "--max-iterations or at its damping limit first (the outputs are written and hold the best "
        "estimate reached; summary.json names the reason in 'result'); 2 bad input (file, options); "
        "3 the cost or the linear system became non-finite.",
    )
    p.add_argument("file", help="g2o or TORO file (VERTEX_SE2/EDGE_SE2, SE3:QUAT, EDGE2/EDGE3 ...)")
    p.add_argument(
        "--backend",
        choices=("jax", "gtsam"),
        default="jax",
        help="jax: this library's sparse solver; gtsam: GTSAM's optimiser on the same graph",
    )
    p.add_argument(
        "--method",
        choices=("lm", "gn"),
        default="lm",
        help="lm: Levenberg-Marquardt; gn: Gauss-Newton (no damping)",
    )
    p.add_argument(
        "--robust",
        choices=("none", "huber", "cauchy", "gm", "dcs"),
        default="none",
        help="robust kernel on loop closures (|i-j| != 1)",
    )
    p.add_argument("--robust-k", type=float, default=1.0, help="kernel parameter (whitened units)")
    p.add_argument("--max-iterations", type=int, default=100, help="accepted steps at most")
    p.add_argument(
        "--tolerance",
        choices=("gtsam", "tight"),
        default="gtsam",
        help="stopping rule: 'gtsam' stops when a step lowers the error by less than 1e-5 of it or "
        "by less than 1e-5 (GTSAM's LevenbergMarquardtParams defaults; default); 'tight' uses "
        "1e-10 and 1e-12 (the library's SolverConfig default, for comparisons to many digits)",
    )
    p.add_argument(
        "--damping",
        choices=("identity", "diagonal"),
        default="identity",
        help="LM damping: lambda * I (identity, GTSAM's default) or lambda * diag(H) "
        "(diagonal, Marquardt's scaling)",
    )
    p.add_argument(
        "--default-information",
        type=float,
        default=None,
        metavar="W",
        help="use W * I for edges without an information matrix (else such files fail)",
    )
    p.add_argument(
        "--bad-information",
        choices=("error", "nearest", "drop"),
        default="error",
        help="edges whose information is not positive definite: fail (default), use the nearest "
        "positive-definite matrix, or drop the edge (each is named in summary.json)",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    import time

    from jaxslam.cli._common import require_file

    require_file(args.file, "pose-graph file")
    import jax
    import numpy as np

    from jaxslam.cli._common import StageBar, prepare_out, write_summary
    from jaxslam.errors import ConfigError
    from jaxslam.io.g2o import load_posegraph, write_g2o
    from jaxslam.plot.posegraph import plot_before_after
    from jaxslam.posegraph import SolverConfig, poses_to_array
    from jaxslam.posegraph.solver import ResultCode

    jax.config.update("jax_enable_x64", True)  # the CLI is an application: float64 like GTSAM
    kw = {}
    if args.default_information is not None:
        if not args.default_information > 0:
            raise ConfigError("--default-information must be > 0")
        kw["default_information"] = args.default_information * np.eye(6)  # EDGE3 (3D) only
    bar = StageBar("pgo", ["read", "compile", "solve", "write"])
    bar("read")
    t_load = time.perf_counter()
    graph, data = load_posegraph(args.file, on_bad_information=args.bad_information, **kw)
    load_s = time.perf_counter() - t_load
    rel_tol, abs_tol = _TOLERANCES[args.tolerance]
    cfg = SolverConfig(
        method=args.method,
        max_iterations=args.max_iterations,
        rel_tol=rel_tol,
        abs_tol=abs_tol,
        kernel=args.robust,
        kernel_k=args.robust_k,
        damping=args.damping,
    )
    # the same quantities for both backends (see the description): prepare (one-off), solve (one
    # cold solve, what a user solving this graph once pays after set-up)
    if args.backend == "jax":
        from jaxslam.posegraph import solve_jit

        bar("compile")
        t0 = time.perf_counter()
        compiled = solve_jit.lower(graph, cfg).compile()
        prepare_s = time.perf_counter() - t0
        bar("solve")
        from jaxslam.posegraph.linsolve import clear_cache

        clear_cache()  # cold: the symbolic analysis is paid inside the solve, as GTSAM's ordering is
        t0 = time.perf_counter()
        res = compiled(graph)
        jax.block_until_ready(res.final_error)
        solve_s = time.perf_counter() - t0
    else:
        from jaxslam.posegraph.gtsam_backend import optimize_gtsam

        bar("compile")  # nothing to compile: GTSAM's conversion
        bar("solve")
        t0 = time.perf_counter()
        res, solve_s = optimize_gtsam(graph, cfg)  # solve_s: optimiser construction + optimize()
        prepare_s = time.perf_counter() - t0 - solve_s  # conversion and the initial error
    N = data.num_poses
    bar("write")
    out = prepare_out(args.out, args)
    after = poses_to_array(res.values.poses)[:N]
    write_g2o(out / "optimized.g2o", data, poses=after)
    plot_before_after(
        data.poses,
        after,
        data.edge_i,
        data.edge_j,
        title=f"{args.file.split('/')[-1]}: error {float(res.initial_error):.4g} -> {float(res.final_error):.4g}",
        path=out / "before_after.png",
    )
    bar.close()
    code = int(res.code)
    write_summary(
        out,
        {
            "file": args.file,
            "backend": args.backend,
            "method": args.method,
            "tolerance": {"rule": args.tolerance, "rel_tol": rel_tol, "abs_tol": abs_tol},
            "robust": args.robust,
            "nodes": N,
            "edges": data.num_edges,
            "dim": data.dim,
            "initial_error": float(res.initial_error),
            "final_error": float(res.final_error),
            "iterations": int(res.iterations),
            "result": ResultCode.NAMES.get(code, str(code)),
            "time_s": solve_s,
            "solve_s": solve_s,
            "prepare_s": prepare_s,
            "prepare": "jit compilation" if args.backend == "jax" else "conversion to GTSAM",
            "load_s": load_s,
            "total_s": load_s + prepare_s + solve_s,
            "compile_s": prepare_s if args.backend == "jax" else 0.0,
            "bad_information": {
                "policy": args.bad_information,
                "repaired": data.repaired_edges,
                "dropped": data.dropped_edges,
                "edges": [b.as_dict() for b in data.bad_information],
            },
        },
        args,
        outputs=[("optimized.g2o", "graph"), "before_after.png"],
        note=f"error {float(res.initial_error):.6g} -> {float(res.final_error):.6g} in "
        f"{int(res.iterations)} iterations, {ResultCode.NAMES.get(code, str(code))}",
    )
    return {ResultCode.CONVERGED: 0, ResultCode.NONFINITE: 3}.get(code, 1)
