"""Offline (teacher-forced) errors per character, and the run's REPORT.md."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from calligrax import geometry
from calligrax.policy import loss, model, normalize
from calligrax.policy.config import ModelConfig
from calligrax.policy.inputs import Batch
from calligrax.train.config import TrainConfig
from calligrax.train.dataset import Dataset, DeviceData, gather_batch
from calligrax.train.step import LOSS_TERMS

# --------------------------------------------------------------------------------------------
# Offline (teacher-forced) evaluation.


@functools.partial(jax.jit, static_argnames=("model_cfg",))
def _window_errors(
    params: Any,
    data: DeviceData,
    norm: normalize.Normalization,
    t_C: jax.Array,
    *,
    model_cfg: ModelConfig,
) -> dict[str, jax.Array]:
    batch = gather_batch(data, t_C, model_cfg.window, model_cfg.glimpse_ahead)
    out = model.policy_apply(params, model_cfg, batch, None, train=False)
    pred, target = out["next_pose_Bx7"], batch.next_pose_Bx7
    err_t = pred[:, :3] - target[:, :3]
    err_r = pred[:, 3:] - geometry.nearest_quaternion(pred[:, 3:], target[:, 3:])
    world_pred = normalize.pose_out(norm, pred)
    world_target = normalize.pose_out(norm, target)
    world_last = normalize.pose_out(norm, batch.pose_BxTx7[:, -1])
    kl = (
        jnp.mean(loss.gaussian_kl(out["mu_BxTxZ"], out["logstd_BxTxZ"]), axis=-1)
        if model_cfg.variational
        else jnp.zeros(t_C.shape)
    )
    return {
        "mae_t": jnp.mean(jnp.abs(err_t), axis=-1),
        "mse_t": jnp.mean(err_t**2, axis=-1),
        "mae_r": jnp.mean(jnp.abs(err_r), axis=-1),
        "mse_r": jnp.mean(err_r**2, axis=-1),
        "mse_image": jnp.mean(
            (out["next_image_BxHxWx3"] - batch.next_image_BxHxWx3) ** 2, axis=(1, 2, 3)
        ),
        "kl": kl,
        "trans_err_mm": 1e3 * jnp.linalg.norm(world_pred[:, :3] - world_target[:, :3], axis=-1),
        "rot_err_deg": geometry.rotation_angle_deg(world_pred[:, 3:], world_target[:, 3:]),
        "hold_err_mm": 1e3 * jnp.linalg.norm(world_last[:, :3] - world_target[:, :3], axis=-1),
        **_pen_errors(out, batch, model_cfg),
    }


def _pen_errors(out: dict, batch: Batch, model_cfg: ModelConfig) -> dict:
    """Per window: the pen-down BCE and whether the head's decision (logit > 0) is right."""
    if not model_cfg.pen_head:
        zeros = jnp.zeros(batch.next_pose_Bx7.shape[0])
        return {"pen": zeros, "pen_correct": jnp.full_like(zeros, jnp.nan)}
    logit, label = out["pen_logit_B"], batch.next_pen_down_B
    return {
        "pen": loss.pen_bce(logit, label),
        "pen_correct": ((logit > 0) == (label > 0.5)).astype(jnp.float32),
    }


class Evaluator:
    """Per-window offline errors of the policy in evaluation mode (z = mu, no augmentation).

    One jit over a fixed chunk of windows (the last one padded), so it compiles once. Per
    window: the unweighted loss terms as `loss.loss_fn` defines them (means over components;
    the KL with the encoder's mu and sigma), the translation error [mm] and the rotation
    angle [deg] of the predicted next pose in the world frame, the image MSE, and the error of
    holding the last pose (a no-motion baseline) [mm].
    """

    def __init__(self, cfg: TrainConfig, dataset: Dataset, chunk: int | None = None):
        self.cfg = cfg
        self.chunk = chunk or max(cfg.batch_size, 64)
        self._data = dataset.device
        self._norm = dataset.norm

    def _chunk(self, params: Any, t_C: np.ndarray) -> dict[str, jax.Array]:
        return _window_errors(
            params, self._data, self._norm, jnp.asarray(t_C), model_cfg=self.cfg.model
        )

    def per_window(self, params: Any, t_V: np.ndarray) -> dict[str, np.ndarray]:
        """The errors of every window ending at frames t_V, host arrays of shape (V,)."""
        t_V = np.asarray(t_V, np.int32)
        n = len(t_V)
        padded = np.resize(t_V, -(-n // self.chunk) * self.chunk)  # repeats t_V to fill
        parts = [
            self._chunk(params, padded[s : s + self.chunk])
            for s in range(0, len(padded), self.chunk)
        ]
        parts = jax.device_get(parts)
        return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}

    def summary(self, params: Any, t_V: np.ndarray) -> dict[str, float]:
        """Means over windows: loss terms, weighted `loss`, RMSE [mm], mean angle [deg]."""
        e = self.per_window(params, t_V)
        return _summarize(e, self.cfg.loss)


def _summarize(e: dict[str, np.ndarray], loss_cfg: loss.LossConfig) -> dict[str, float]:
    out = {k: float(np.mean(e[k], dtype=np.float64)) for k in LOSS_TERMS}
    out["loss"] = sum(getattr(loss_cfg, k) * out[k] for k in LOSS_TERMS)
    out["trans_rmse_mm"] = float(np.sqrt(np.mean(np.square(e["trans_err_mm"], dtype=np.float64))))
    out["rot_err_deg"] = float(np.mean(e["rot_err_deg"], dtype=np.float64))
    out["rot_err_p95_deg"] = float(np.percentile(e["rot_err_deg"], 95))
    out["image_mse"] = out["mse_image"]
    out["hold_rmse_mm"] = float(np.sqrt(np.mean(np.square(e["hold_err_mm"], dtype=np.float64))))
    out["pen_accuracy"] = float(np.mean(e["pen_correct"], dtype=np.float64))  # NaN: no head
    out["windows"] = len(e["trans_err_mm"])
    return out


def offline_report(evaluator: Evaluator, params: Any, dataset: Dataset) -> dict[str, Any]:
    """Teacher-forced errors per character on the validation demonstrations and on as many
    training demonstrations (the first of each character), plus "all" rows."""
    cfg = evaluator.cfg
    n_val = cfg.data.val_per_character
    report: dict[str, Any] = {}
    for split, keep in (
        ("val", lambda r: r.split == "val"),
        ("train", lambda r: r.split == "train" and r.index < n_val + max(n_val, 1)),
    ):
        rows = {}
        refs = [r for r in dataset.demos if keep(r)]
        if not refs:
            continue
        t_V = np.concatenate([np.arange(r.start, r.start + r.steps - 1) for r in refs])
        char_V = np.concatenate([np.full(r.steps - 1, r.char) for r in refs])
        e = evaluator.per_window(params, t_V)
        for c in cfg.data.characters:
            mask = char_V == c
            if mask.any():
                rows[c] = _summarize({k: v[mask] for k, v in e.items()}, cfg.loss)
                rows[c]["demos"] = sum(r.char == c for r in refs)
        rows["all"] = _summarize(e, cfg.loss)
        rows["all"]["demos"] = len(refs)
        report[split] = rows
    return report


def _speed(report: dict) -> str:
    """The speed of the updates this process made, and which they were."""
    speed = (
        f"{report['steps_per_s']:.2f} steps/s ({report['samples_per_s']:.0f} samples/s), "
        f"{report['wall_s'] / 60:.1f} min"
    )
    first = report.get("first_step", 0)
    if not first:
        return f": {speed} in all"
    return f"; its last segment (steps {first} to {report['step']}: a DAgger round or a resume): {speed}"


def report_markdown(report: dict, cfg: TrainConfig) -> str:
    """REPORT.md: the offline errors per character as tables."""
    lines = [
        f"# Training report: {Path(report['run_dir']).name}",
        "",
        f"Config `{cfg.name}`, {report['step']} steps of batch {cfg.batch_size} on "
        f"{report['device']}{_speed(report)}.",
        "",
        "Offline (teacher-forced) errors of the next-pose prediction: the recorded window in, "
        "z = mu, no augmentation. Translation RMSE over windows of the 3D tip error; rotation: "
        "the sign-invariant angle between the predicted and recorded pen orientation; image: "
        "MSE of the predicted next camera frame in [0, 1]. `hold` is the RMSE of predicting "
        "no motion (the last pose), for scale.",
    ]
    for split, title in (
        ("val", "Validation demonstrations"),
        ("train", "Training demonstrations"),
    ):
        rows = report["offline"].get(split)
        if not rows:
            continue
        lines += [
            "",
            f"## {title}",
            "",
            "| character | demos | windows | translation RMSE [mm] | rotation mean [deg] "
            "| rotation p95 [deg] | image MSE | hold RMSE [mm] | pen-down accuracy |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for c, r in rows.items():
            lines.append(
                f"| {c} | {r['demos']} | {r['windows']} | {r['trans_rmse_mm']:.2f} | "
                f"{r['rot_err_deg']:.2f} | {r['rot_err_p95_deg']:.2f} | {r['image_mse']:.5f} | "
                f"{r['hold_rmse_mm']:.2f} | {r.get('pen_accuracy', float('nan')):.3f} |"
            )
    lines += ["", "Loss curves: loss_curves.png; per-step metrics: metrics.jsonl.", ""]
    return "\n".join(lines)
