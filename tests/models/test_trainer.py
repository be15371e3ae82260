"""Tests for ``ttp.models.trainer``, ``ttp.models.objective`` and ``ttp.models.evaluation``.

References: an uninterrupted run for the resumed one (tensors compared exactly); the loss
functions of ``ttp.losses`` called directly for the objective's terms; warped images for the
equivariance matrices; ``ttp.metrics`` for the evaluation.
"""

from __future__ import annotations

import csv
import itertools
import json
import math

import pytest
import torch
from model_builders import keypoint_matrix, tiny_dataset, tiny_model

from ttp._io import atomic_save
from ttp.data import flip_keypoints
from ttp.losses import random_affine_matrices
from ttp.metrics import aligned_vertex_error, mask_iou, rotation_error
from ttp.models._runtime import rng_state, seed_everything, set_rng_state
from ttp.models.evaluation import EVAL_SIGMA, METRICS, evaluate, per_image_metrics, summarize
from ttp.models.objective import (
    TERMS,
    EquivarianceWarps,
    LossWeights,
    TrainingObjective,
)
from ttp.models.reconstruction import silhouette_sigma
from ttp.models.train_config import TrainConfig
from ttp.models.trainer import Trainer
from ttp.render import soft_silhouette
from ttp.solvers import PoseDeformSolver

KP_FLIP = torch.tensor([1, 0, 2, 4, 3])


@pytest.fixture(scope="module")
def data():
    return tiny_dataset(8, 16, seed=0)


def _config(**changes) -> TrainConfig:
    base = TrainConfig(
        steps=4, rigid_steps=2, batch_size=4, progress=False, log_every=1, checkpoint_every=2
    )
    return base.replace(**changes)


def _trainer(data, config, tmp_path=None, kind="ttp", **kwargs) -> Trainer:
    model = tiny_model(kind, seed=0)
    return Trainer(
        model,
        data,
        config,
        output_dir=tmp_path,
        keypoint_matrix=keypoint_matrix(),
        keypoint_flip=KP_FLIP,
        **kwargs,
    )


def _rows(path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------ configuration


def test_config_and_weights_validation() -> None:
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="rigid_steps"):
        TrainConfig(rigid_steps=-1)
    with pytest.raises(ValueError, match="lr"):
        TrainConfig(lr=0.0)
    for bad in (0.0, -1e-4, math.nan, math.inf, True, "1e-4"):
        with pytest.raises(ValueError, match="sigma: expected a positive finite number"):
            TrainConfig(sigma=bad)
    with pytest.raises(ValueError, match="batchnorm: expected one of 'local', 'sync', 'frozen'"):
        TrainConfig(batchnorm="none")
    with pytest.raises(TypeError, match="weights"):
        TrainConfig(weights={"mask": 1.0})
    with pytest.raises(ValueError, match="mask: expected a non-negative weight"):
        LossWeights(mask=-1.0)
    with pytest.raises(ValueError, match="scale"):
        EquivarianceWarps(scale=(1.2, 0.7))
    assert LossWeights.without_keypoints(mask=1.0).as_dict()["mask"] == 1.0
    assert TrainConfig().as_dict()["weights"]["keypoints"] == LossWeights().keypoints


def test_quick_config_and_stage_weights() -> None:
    quick = TrainConfig.quick(keypoints=False, steps=10)
    assert quick.steps == 10 and quick.batch_size == 16 and quick.render_size is None
    assert quick.sigma == EVAL_SIGMA
    assert quick.weights.texture == 0 and quick.weights.keypoints == 0
    assert TrainConfig.quick().weights.keypoints == 5.0
    rigid = LossWeights(texture=0.0)
    config = TrainConfig(rigid_steps=2, rigid_weights=rigid)
    assert config.stage_weights(1) is rigid and config.stage_weights(2) is config.weights
    plain = TrainConfig(rigid_steps=2)
    assert plain.stage_weights(0) is plain.weights
    with pytest.raises(TypeError, match="rigid_weights"):
        TrainConfig(rigid_weights={"mask": 1.0})


def test_trainer_argument_errors(data) -> None:
    with pytest.raises(ValueError, match="dataset: expected at least batch_size=16"):
        _trainer(data, _config(batch_size=16))
    with pytest.raises(TypeError, match="model"):
        Trainer(torch.nn.Linear(1, 1), data, _config())
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="batchnorm: 'sync'"):
            _trainer(data, _config(batchnorm="sync"))


# ------------------------------------------------------------------ objective


def test_distance_field_is_repeatable(data) -> None:
    """Exact resumption needs the masks' distance fields bit-identical from call to call."""
    from ttp.losses import silhouette_distance_field

    mask = data.batch(list(range(8)))["mask"]
    field = silhouette_distance_field(mask)
    assert all(torch.equal(field, silhouette_distance_field(mask)) for _ in range(3))


def test_flip_keypoints() -> None:
    kp = torch.tensor([[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.7, 0.8], [0.9, 1.0]]])
    vis = torch.tensor([[1.0, 0.0, 1.0, 1.0, 0.0]])
    flipped, fvis = flip_keypoints(kp, vis, KP_FLIP)
    torch.testing.assert_close(flipped[0, 0], torch.tensor([-0.3, 0.4]))
    torch.testing.assert_close(flipped[0, 3], torch.tensor([-0.9, 1.0]))
    torch.testing.assert_close(fvis, torch.tensor([[0.0, 1.0, 1.0, 0.0, 1.0]]))


def test_objective_terms_and_total(data) -> None:
    model = tiny_model("ttp")
    batch = data.batch([0, 1, 2])
    objective = TrainingObjective(
        model, LossWeights(), keypoint_matrix=keypoint_matrix(), keypoint_flip=KP_FLIP
    )
    warps = random_affine_matrices(6, 16, 16, generator=torch.Generator().manual_seed(0))
    total, terms = objective(batch, deform=True, warps=warps)
    off_by_default = {"texture_ssim", "point_keypoints", "camera"}
    expected = set(LossWeights().as_dict()) - off_by_default
    assert set(terms) == expected | {"converged"}
    w = LossWeights()
    weighted = sum(getattr(w, k) * v for k, v in terms.items() if k != "converged")
    torch.testing.assert_close(total, weighted)
    _, rigid = objective(batch, deform=False, warps=warps)
    assert "deformation" not in rigid and "basis_arap" not in rigid and "arap" in rigid
    none = TrainingObjective(model, LossWeights.without_keypoints(camera_flip=0.0, texture=0.0))
    _, terms = none(batch, warps=warps[:3])
    assert {"keypoints", "camera_flip", "texture"}.isdisjoint(terms)


def test_every_term_alone_is_the_forward_term(data) -> None:
    """TERMS lists every weight, and each term method on one reconstruction gives the
    forward's value: the terms can be computed and tested one at a time."""
    assert set(TERMS) == set(LossWeights().as_dict())
    model = tiny_model("ttp")
    batch = data.batch([0, 1])
    weights = LossWeights(texture_ssim=0.5, point_keypoints=1.0, camera=1.0)
    objective = TrainingObjective(
        model, weights, keypoint_matrix=keypoint_matrix(), keypoint_flip=KP_FLIP
    )
    warps = random_affine_matrices(4, 16, 16, generator=torch.Generator().manual_seed(0))
    _, terms = objective(batch, warps=warps)
    step = objective.reconstruct(batch, weights, warps=warps)
    assert step.flipped and step.image.shape[0] == 2 * step.batch_size == 4
    for name in TERMS:
        torch.testing.assert_close(getattr(objective, f"{name}_term")(step), terms[name])
    rigid = objective.reconstruct(batch, weights, deform=False, warps=warps)
    assert objective.deformation_term(rigid) is None and objective.basis_arap_term(rigid) is None


def test_objective_terms_match_the_losses(data) -> None:
    from ttp.losses import chamfer_consistency_loss, cycle_loss, mask_loss
    from ttp.losses import silhouette_distance_field as field

    model = tiny_model("ttp")
    batch = data.batch([0, 1])
    only = {k: 0.0 for k in LossWeights().as_dict()}
    weights = LossWeights(**{**only, "mask": 1.0, "cycle": 1.0, "chamfer_consistency": 1.0})
    _, terms = TrainingObjective(model, weights, cull_backfaces=False)(batch)
    out = model(batch["image"])
    sil = model.render(out, size=16, texture=False, mirrored=False).silhouette
    torch.testing.assert_close(terms["mask"], mask_loss(sil, batch["mask"]))
    torch.testing.assert_close(terms["cycle"], cycle_loss(out.points2d, out.projected))
    torch.testing.assert_close(
        terms["chamfer_consistency"],
        chamfer_consistency_loss(out.points2d, field(batch["mask"])),
    )


def test_trainer_renders_the_mask_term_at_the_configs_sigma(data) -> None:
    from ttp.losses import mask_loss

    only = {k: 0.0 for k in LossWeights().as_dict()}
    weights = LossWeights(**{**only, "mask": 1.0})
    batch = data.batch([0, 1])
    for sigma in (None, 1e-4, 3e-3):
        trainer = _trainer(data, _config(weights=weights, sigma=sigma))
        trainer.objective.cull_backfaces = False
        _, terms = trainer.objective(batch)
        model = trainer.model
        out = model(batch["image"])
        sil = model.render(out, size=16, sigma=sigma, texture=False, mirrored=False).silhouette
        torch.testing.assert_close(terms["mask"], mask_loss(sil, batch["mask"]))
        if sigma is not None:  # not the default of the render size
            default = model.render(out, size=16, texture=False, mirrored=False).silhouette
            assert not torch.allclose(sil, default)


def test_point_keypoint_and_camera_terms(data) -> None:
    from ttp.data import camera_from_batch
    from ttp.losses import camera_loss, keypoint_reprojection_loss

    model = tiny_model("ttp")
    batch = data.batch([0, 1])
    only = {k: 0.0 for k in LossWeights().as_dict()}
    weights = LossWeights(**{**only, "point_keypoints": 2.0, "camera": 3.0})
    objective = TrainingObjective(model, weights, keypoint_matrix=keypoint_matrix())
    total, terms = objective(batch)
    assert set(terms) == {"point_keypoints", "camera", "converged"}
    out = model(batch["image"])
    visibility = batch["keypoint_visibility"].float()
    expected = keypoint_reprojection_loss(
        out.points2d, batch["keypoints"], keypoint_matrix(), visibility
    )
    torch.testing.assert_close(terms["point_keypoints"], expected)
    torch.testing.assert_close(terms["camera"], camera_loss(out.camera, camera_from_batch(batch)))
    torch.testing.assert_close(total, 2.0 * terms["point_keypoints"] + 3.0 * terms["camera"])
    total.backward()
    assert model.head.weight.grad.abs().sum() > 0
    # CMR regresses no points: the point term is skipped, the camera term is not
    _, cmr_terms = TrainingObjective(tiny_model("cmr"), weights, keypoint_matrix=keypoint_matrix())(
        batch
    )
    assert set(cmr_terms) == {"camera", "converged"}
    with pytest.raises(ValueError, match="ground-truth camera"):
        objective({k: v for k, v in batch.items() if k != "rotation"})


def test_learning_rate_schedules() -> None:
    constant = TrainConfig(steps=100)
    assert all(constant.lr_factor(s) == 1.0 for s in (0, 50, 99))
    cosine = TrainConfig(steps=100, schedule="cosine", warmup_steps=10)
    assert cosine.lr_factor(0) == pytest.approx(0.1) and cosine.lr_factor(9) == pytest.approx(1)
    assert cosine.lr_factor(10) == pytest.approx(1.0)
    assert cosine.lr_factor(55) == pytest.approx(0.5)
    assert cosine.lr_factor(100) == pytest.approx(0.0, abs=1e-12)
    factors = [cosine.lr_factor(s) for s in range(10, 100)]
    assert all(a >= b for a, b in itertools.pairwise(factors))
    with pytest.raises(ValueError, match="schedule"):
        TrainConfig(schedule="linear")
    with pytest.raises(ValueError, match="warmup_steps"):
        TrainConfig(steps=10, schedule="cosine", warmup_steps=11)
    with pytest.raises(ValueError, match="warmup_steps"):
        TrainConfig(steps=10, warmup_steps=2)  # constant: no warm-up
    with pytest.raises(ValueError, match="step"):
        cosine.lr_factor(-1)


def test_cosine_schedule_sets_the_optimizer_rates(data) -> None:
    config = _config().replace(schedule="cosine", warmup_steps=1, lr=1e-2, shape_lr=1e-3)
    trainer = _trainer(data, config, None)
    trainer.train_step()
    rates = [group["lr"] for group in trainer.optimizer.param_groups]
    assert rates == pytest.approx([1e-2 * config.lr_factor(0), 1e-3 * config.lr_factor(0)])
    trainer.train_step()
    rates = [group["lr"] for group in trainer.optimizer.param_groups]
    assert rates == pytest.approx([1e-2 * config.lr_factor(1), 1e-3 * config.lr_factor(1)])


def test_objective_for_cmr_and_errors(data) -> None:
    model = tiny_model("cmr")
    batch = data.batch([0, 1])
    objective = TrainingObjective(
        model, LossWeights(), keypoint_matrix=keypoint_matrix(), keypoint_flip=KP_FLIP
    )
    total, terms = objective(batch)
    assert "cycle" not in terms and "visibility" not in terms and "keypoints" in terms
    total.backward()
    assert model.quaternion_head.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="keypoint_matrix"):
        TrainingObjective(model, LossWeights())(batch)
    with pytest.raises(ValueError, match="keypoint_flip"):
        TrainingObjective(model, LossWeights(), keypoint_matrix=keypoint_matrix())(batch)
    with pytest.raises(TypeError, match="model"):
        TrainingObjective(torch.nn.Linear(1, 1))


# ------------------------------------------------------------------ training, logs, resume


def test_fit_stages_logs_and_checkpoint(data, tmp_path) -> None:
    trainer = _trainer(data, _config(), tmp_path)
    basis = trainer.model.basis.detach().clone()
    head = trainer.model.head.weight.detach().clone()
    trainer.fit(until=2)
    assert torch.equal(trainer.model.basis, basis)  # the rigid stage leaves the basis alone
    assert not torch.equal(trainer.model.head.weight, head)
    result = trainer.fit()
    assert result.step == 4 and not torch.equal(trainer.model.basis, basis)
    rows = _rows(tmp_path / "log.csv")
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert [int(r["stage"]) for r in rows] == [1, 1, 2, 2]
    assert rows[0]["deformation"] == "" and float(rows[-1]["deformation"]) >= 0
    assert all(math.isfinite(float(r["total"])) for r in rows)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["step"] == 4 and summary["model"] == "TTP"
    assert summary["final"]["total"] == pytest.approx(float(rows[-1]["total"]))
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["step"] == 4 and state["sampler"] == {"epoch": 2, "batch": 0}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files
    again = _trainer(data, _config(), tmp_path).fit()  # a finished run: nothing to do
    assert again.step == 4 and again.resumed_from == 4
    assert again.losses["total"] == pytest.approx(float(rows[-1]["total"]))


class _Crash(Exception):
    """The simulated kill of a training run."""


class _CrashingData:
    """The dataset, raising on the ``crash_at``-th batch it loads (a kill mid-run)."""

    def __init__(self, data, crash_at: int) -> None:
        self.data, self.crash_at, self.loads = data, crash_at, 0

    def __len__(self) -> int:
        return len(self.data)

    def batch(self, indices):
        self.loads += 1
        if self.loads == self.crash_at:
            raise _Crash
        return self.data.batch(indices)


@pytest.mark.parametrize("kind", ["ttp", "cmr"])
def test_killed_run_resumes_exactly(data, tmp_path, kind: str) -> None:
    config = _config(steps=5, rigid_steps=2, checkpoint_every=2)
    reference = _trainer(data, config, tmp_path / "ref", kind)
    reference.fit()
    crashing = _trainer(_CrashingData(data, crash_at=4), config, tmp_path / "run", kind)
    with pytest.raises(_Crash):
        crashing.fit()  # logged steps 1-3, checkpointed step 2, killed loading step 4
    assert len(_rows(tmp_path / "run" / "log.csv")) == 3
    resumed = _trainer(data, config, tmp_path / "run", kind)
    result = resumed.fit()
    assert result.resumed_from == 2 and result.step == 5
    for (name, a), b in zip(
        reference.model.state_dict().items(), resumed.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    opt_a, opt_b = reference.optimizer.state_dict(), resumed.optimizer.state_dict()
    for key, state in opt_a["state"].items():
        for name, value in state.items():
            assert torch.equal(value, opt_b["state"][key][name]), (key, name)
    ref_rows, rows = _rows(tmp_path / "ref" / "log.csv"), _rows(tmp_path / "run" / "log.csv")
    assert [r["step"] for r in rows] == ["1", "2", "3", "4", "5"]
    for a, b in zip(ref_rows, rows, strict=True):
        a.pop("seconds"), b.pop("seconds")
        assert a == b


def test_rigid_weights_apply_to_the_first_stage(data, tmp_path) -> None:
    rigid = LossWeights(texture=0.0, camera_flip=0.0)
    _trainer(data, _config(rigid_weights=rigid), tmp_path).fit()
    rows = _rows(tmp_path / "log.csv")
    assert [r["texture"] == "" for r in rows] == [True, True, False, False]
    assert [r["camera_flip"] == "" for r in rows] == [True, True, False, False]


def test_resume_refuses_another_config(data, tmp_path) -> None:
    _trainer(data, _config(steps=2), tmp_path).fit()
    with pytest.raises(ValueError, match=r"config: .* other settings: \['lr'\]"):
        _trainer(data, _config(steps=2, lr=0.5), tmp_path).fit()
    assert _trainer(data, _config(steps=2, log_every=2), tmp_path).fit().resumed_from == 2


def test_a_corrupt_checkpoint_is_one_clear_error(data, tmp_path) -> None:
    _trainer(data, _config(steps=2), tmp_path).fit()
    checkpoint = tmp_path / "checkpoint.pt"
    checkpoint.write_bytes(checkpoint.read_bytes()[:300])  # truncated
    with pytest.raises(ValueError, match=r"checkpoint\.pt: not a readable checkpoint"):
        _trainer(data, _config(steps=2), tmp_path).fit()


def test_batches_cover_each_epoch_once(data) -> None:
    trainer = _trainer(data, _config())
    epoch0 = trainer.batch_indices(0) + trainer.batch_indices(1)
    assert sorted(epoch0) == list(range(8))
    assert trainer.batch_indices(2) != trainer.batch_indices(0)  # reshuffled per epoch
    assert trainer.batch_indices(3) == _trainer(data, _config()).batch_indices(3)


def test_batchnorm_frozen_keeps_running_statistics(data) -> None:
    trainer = _trainer(data, _config(steps=1, batchnorm="frozen"))
    mean = trainer.model.encoder.trunk.bn1.running_mean.clone()
    trainer.fit()
    assert torch.equal(trainer.model.encoder.trunk.bn1.running_mean, mean)


def test_runtime_helpers(tmp_path) -> None:
    seed_everything(3)
    state = rng_state()
    a = torch.rand(2)
    set_rng_state(state)
    assert torch.equal(torch.rand(2), a)
    path = tmp_path / "x.pt"
    atomic_save({"a": torch.ones(1)}, path)
    atomic_save({"a": torch.zeros(1)}, path)
    assert torch.load(path, weights_only=True)["a"].item() == 0.0
    assert [p.name for p in tmp_path.iterdir()] == ["x.pt"]
    with pytest.raises(ValueError, match="seed"):
        seed_everything(-1)


# ------------------------------------------------------------------ evaluation


def test_evaluate_metrics_against_the_metrics(data) -> None:
    model = tiny_model("ttp").eval()
    result = evaluate(model, data, keypoint_matrix=keypoint_matrix(), batch_size=3)
    assert tuple(result) == METRICS
    batch = data.batch(list(range(8)))
    with torch.no_grad():
        out = model(batch["image"])
    errors = rotation_error(out.camera.rotation, batch["rotation"])
    assert result["rotation_error_deg"] == pytest.approx(float(errors.mean()), rel=1e-5)
    assert result["rotation_error_median_deg"] == pytest.approx(float(errors.median()), rel=1e-5)
    values = per_image_metrics(model, data, keypoint_matrix=keypoint_matrix(), batch_size=5)
    assert values["rotation_error_deg"].shape == (8,) and values["mask_iou"].shape == (8,)
    assert summarize(values) == pytest.approx(result, rel=1e-6)
    with pytest.raises(ValueError, match="values"):
        summarize({"rotation_error_deg": values["rotation_error_deg"]})
    expected_v = aligned_vertex_error(out.vertices, batch["vertices"], 1.0).mean()
    assert result["vertex_error"] == pytest.approx(float(expected_v), rel=1e-4)
    assert 0 <= result["mask_iou"] <= 1 and 0 <= result["pck_0.1"] <= result["pck_0.15"] <= 1
    assert model.training is False


def test_evaluate_mask_iou_uses_ttps_evaluation_sharpness(data) -> None:
    model = tiny_model("ttp").eval()
    batch = data.batch(list(range(8)))
    with torch.no_grad():
        out = model(batch["image"])
    size = batch["image"].shape[-1]

    def iou(sigma: float) -> float:
        return float(
            mask_iou(soft_silhouette(out.verts_ndc, model.faces, size, sigma), batch["mask"])
        )

    assert EVAL_SIGMA == 1e-4  # TTP's nnutils/nmr.py: BlendParams(sigma=1e-4)
    assert evaluate(model, data)["mask_iou"] == pytest.approx(iou(EVAL_SIGMA), rel=1e-5)
    training = evaluate(model, data, sigma=None)["mask_iou"]
    assert training == pytest.approx(iou(silhouette_sigma(size)), rel=1e-5)
    assert evaluate(model, data, sigma=3e-3)["mask_iou"] == pytest.approx(iou(3e-3), rel=1e-5)
    for bad in (0.0, -1e-4, math.nan, math.inf, True, "1e-4"):
        with pytest.raises(ValueError, match="sigma: expected a positive finite number"):
            evaluate(model, data, sigma=bad)


def test_evaluate_solver_swap_and_missing_ground_truth(data) -> None:
    model = tiny_model("ttp")
    solver = model.solver
    one = evaluate(model, data, solver=PoseDeformSolver(method="alternate", n_iters=1))
    assert model.solver is solver and model.training
    assert set(one) == {
        "mask_iou",
        "rotation_error_deg",
        "rotation_error_median_deg",
        "vertex_error",
    }
    images_only = [{"image": s["image"], "mask": s["mask"]} for s in (data[i] for i in range(4))]
    assert set(evaluate(model, images_only)) == {"mask_iou"}
    with pytest.raises(ValueError, match="solver: CMRBaseline has no solver"):
        evaluate(tiny_model("cmr"), data, solver=solver)
