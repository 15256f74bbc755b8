"""PCRNet: losses against NumPy/SciPy references, gradients against finite differences, a small
model that learns, checkpoints, and the evaluation CLI."""

from __future__ import annotations

import json
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from jaxslam.errors import CheckpointError, ConfigError
from jaxslam.registration.learned import (
    PairConfig,
    PCRNetConfig,
    TrainConfig,
    batch_loss,
    chamfer_distance,
    init_params,
    iterative,
    load_checkpoint,
    make_pairs,
    pcrnet_config,
    rotation_error_deg,
    save_checkpoint,
    sinkhorn_emd,
    train,
    train_config,
)

# boxes only: the family a tiny network learns within a test's budget
_PAIRS = PairConfig(num_points=32, families=(0,))
_TRAIN = TrainConfig(
    steps=240,
    batch_size=16,
    learning_rate=3e-3,
    decay_steps=120,
    train_iterations=1,
    eval_every=80,
    eval_pairs=32,
    pairs=_PAIRS,
)
_MODEL = PCRNetConfig((16, 32), (32,), iterations=4)


@pytest.fixture(scope="module")
def trained():
    return train(0, _MODEL, _TRAIN)


def test_small_model_learns_and_beats_identity(trained):
    held = make_pairs((0, 1), _TRAIN.eval_pairs, _PAIRS)  # the training monitor's held-out pairs
    identity = float(np.mean(rotation_error_deg(np.eye(4), held.transform.astype(np.float64))))
    errs = trained.eval_rotation_errors_deg
    assert np.all(np.isfinite(trained.losses))
    # the untrained network returns about the identity; 240 tiny steps must cut the error
    # (measured: 38.7 -> 32.0 -> 27.1 -> 28.4 deg against 38.3 for the identity)
    assert errs[0] > 0.8 * identity
    assert errs[-1] < 0.85 * identity, (identity, errs)
    assert errs[-1] < 0.85 * errs[0] and errs[2] < errs[1] < errs[0], errs
    assert np.mean(trained.losses[-24:]) < 0.8 * np.mean(trained.losses[:24]), trained.losses


def _chamfer_ref(a, b):
    d = cdist(a, b, "sqeuclidean")
    return d.min(1).mean() + d.min(0).mean()


def test_chamfer_matches_scipy_with_masks():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(13, 3)), rng.normal(size=(9, 3))
    assert float(chamfer_distance(a, b)) == pytest.approx(_chamfer_ref(a, b), rel=1e-12)
    am = np.arange(13) < 10
    bm = np.arange(9) != 4
    got = float(chamfer_distance(a, b, am, bm))
    assert got == pytest.approx(_chamfer_ref(a[am], b[bm]), rel=1e-12)
    assert float(chamfer_distance(a, a)) == 0.0


def _sinkhorn_ref(a, b, eps, iters):
    """Plain (non-log) Sinkhorn scaling, uniform weights, squared-Euclidean cost."""
    C = cdist(a, b, "sqeuclidean")
    K = np.exp(-C / eps)
    mu, nu = np.full(len(a), 1 / len(a)), np.full(len(b), 1 / len(b))
    v = np.ones(len(b))
    for _ in range(iters):
        u = mu / (K @ v)
        v = nu / (K.T @ u)
    P = u[:, None] * K * v[None, :]
    return float(np.sum(P * C))


def test_sinkhorn_matches_numpy_and_tends_to_exact_emd():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(8, 3)), rng.normal(size=(8, 3)) + 0.3
    C = cdist(a, b, "sqeuclidean")
    r, c = linear_sum_assignment(C)
    exact = C[r, c].mean()
    assert float(sinkhorn_emd(a, b, 0.5, 500)) == pytest.approx(
        _sinkhorn_ref(a, b, 0.5, 500), rel=1e-9
    )
    gaps = [abs(float(sinkhorn_emd(a, b, eps, 3000)) - exact) for eps in (0.5, 0.1, 0.02)]
    assert gaps[0] > gaps[1] > gaps[2]
    assert gaps[2] < 0.02 * exact


def test_loss_gradient_matches_finite_differences():
    model = PCRNetConfig((4, 6), (5,), iterations=2)
    params = init_params(jax.random.PRNGKey(3), model, jnp.float64)
    # larger output weights than at initialisation so the pose path is exercised
    head = params.head[:-1] + (params.head[-1]._replace(weight=params.head[-1].weight * 100),)
    params = params._replace(head=head)
    pairs = make_pairs(5, 2, PairConfig(num_points=8), np.float64)
    cfg = TrainConfig(train_iterations=2, loss="chamfer", pose_weight=0.5)
    f = jax.jit(lambda p: batch_loss(p, pairs, model, cfg))
    g = jax.grad(f)(params)
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(g))
    check_grads(f, (params,), order=1, modes=("rev",), eps=1e-6, atol=1e-5, rtol=1e-5)


def test_emd_gradient_matches_finite_differences():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    f = jax.jit(lambda x: sinkhorn_emd(x, b, 0.5, 100))
    check_grads(f, (a,), order=1, modes=("rev",), eps=1e-6, atol=1e-6, rtol=1e-6)


def test_iterative_composes_and_follows_dtype(trained):
    pairs = make_pairs(7, 2, _PAIRS)
    s, t = jnp.asarray(pairs.source[0]), jnp.asarray(pairs.template[0])
    it = jax.jit(iterative, static_argnames=("config", "iterations"))
    res = it(trained.params, s, t, config=_MODEL)
    assert res.transform.parameters().dtype == jnp.float32
    assert res.iterates.parameters().shape == (_MODEL.iterations, 7)
    np.testing.assert_allclose(res.iterates.parameters()[-1], res.transform.parameters(), atol=1e-6)
    # two iterations from the one-iteration estimate equal three iterations from the identity
    one = it(trained.params, s, t, config=_MODEL, iterations=1).transform
    more = it(trained.params, s, t, config=_MODEL, iterations=2, init=one).transform
    three = it(trained.params, s, t, config=_MODEL, iterations=3).transform
    np.testing.assert_allclose(more.as_matrix(), three.as_matrix(), atol=1e-4)


def test_checkpoint_round_trip(trained, tmp_path):
    path = save_checkpoint(tmp_path / "ck.npz", trained.params, _MODEL, {"steps": 240})
    ck = load_checkpoint(path)
    assert ck.config == _MODEL and ck.metadata == {"steps": 240}
    for x, y in zip(
        jax.tree_util.tree_leaves(ck.params), jax.tree_util.tree_leaves(trained.params), strict=True
    ):
        np.testing.assert_array_equal(x, y)
    with np.load(path, allow_pickle=False) as z:
        assert int(z["schema_version"]) == 1


def test_bad_checkpoints_raise_named_errors(trained, tmp_path):
    good = save_checkpoint(tmp_path / "good.npz", trained.params, _MODEL)
    raw = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="trunc.npz"):
        load_checkpoint(tmp_path / "trunc.npz")
    (tmp_path / "text.npz").write_text("not a checkpoint")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "text.npz")
    with np.load(good, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(tmp_path / "v2.npz", **(arrays | {"schema_version": np.asarray(2)}))
    with pytest.raises(CheckpointError, match="version 2"):
        load_checkpoint(tmp_path / "v2.npz")
    bad_cfg = json.loads(str(arrays["config"])) | {"head_widths": [33]}
    np.savez(tmp_path / "shape.npz", **(arrays | {"config": np.asarray(json.dumps(bad_cfg))}))
    with pytest.raises(CheckpointError, match="head/0"):
        load_checkpoint(tmp_path / "shape.npz")
    np.savez(tmp_path / "missing.npz", **{k: v for k, v in arrays.items() if k != "encoder/1/bias"})
    with pytest.raises(CheckpointError, match="encoder/1"):
        load_checkpoint(tmp_path / "missing.npz")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "absent.npz")
    assert zipfile.is_zipfile(good)


def test_configs_reject_bad_values():
    with pytest.raises(ConfigError):
        PCRNetConfig((0, 4), (4,))
    with pytest.raises(ConfigError):
        TrainConfig(loss="l2")
    with pytest.raises(ConfigError):
        PairConfig(families=(7,))
    with pytest.raises(ConfigError):
        pcrnet_config("huge")
    assert train_config("full").pairs.num_points == 1024
    assert pcrnet_config("full").point_widths == (64, 64, 64, 128, 1024)


def test_eval_cli_quick(trained, tmp_path, capsys):
    from jaxslam.cli.main import main

    ck = save_checkpoint(tmp_path / "ck.npz", trained.params, _MODEL, {"num_points": 32})
    out = tmp_path / "eval"
    rc = main(
        ["pcrnet", "eval", "--quick", "--checkpoint", str(ck), "--pairs", "8", "--out", str(out)]
    )
    assert rc == 0
    # the CLI contract (tests/cli/test_contract.py lists this test as the one that covers "pcrnet eval")
    from jaxslam.cli._common import closing_problems, contract_problems

    assert contract_problems(out, "pcrnet eval") == []
    assert closing_problems(capsys.readouterr().out, out, "pcrnet eval") == []
    s = json.loads((out / "summary.json").read_text())
    for key in (
        "pcrnet_rot_err_deg",
        "icp_rot_err_deg",
        "pcrnet_icp_rot_err_deg",
        "identity_rot_err_deg",
        "pcrnet_trans_err",
        "icp_success_5deg_0.05",
        "pcrnet_icp_success_20deg_0.2",
    ):
        assert np.isfinite(s[key]), key
    assert s["pairs"] == 8 and (out / "errors.png").stat().st_size > 0
    # the initial misalignment of 8 pairs drawn with +-45 deg per axis is large
    assert s["identity_rot_err_deg"] > 20
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 truncated")
    assert (
        main(["pcrnet", "eval", "--checkpoint", str(tmp_path / "bad.npz"), "--out", str(out)]) == 2
    )


def test_train_cli_ctrl_c_saves_the_weights_reached(tmp_path, ctrl_c_at_update):
    """A SIGINT at step 3 of 200: training stops there and the checkpoint, loss curve and summary
    of those 3 steps are written; the checkpoint loads and has the network's shapes."""
    from jaxslam.cli.main import main

    ctrl_c_at_update(3)
    argv = [
        "pcrnet",
        "train",
        "--width",
        "tiny",
        "--steps",
        "200",
        "--points",
        "32",
        "--out",
        str(tmp_path),
    ]
    assert main(argv) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["interrupted"] is True and s["steps"] == 3
    assert s["held_out_eval_steps"] == [0, 3]
    params, model, meta = load_checkpoint(tmp_path / "checkpoint.npz")
    assert model == pcrnet_config("tiny") and meta["steps"] == 3
    assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(params))
    assert (tmp_path / "loss_curve.png").stat().st_size > 1000
