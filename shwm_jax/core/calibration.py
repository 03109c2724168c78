"""Calibration of the ensemble's regression uncertainty (paper Table 5, done properly).

Per valid transition of a split and latent dim d: predicted variance ``var_m z^(m)_d`` (the
ensemble's population variance) and observed error ``(zbar_d - z*_d)^2`` of the ensemble mean
against the target z* = sg([d_{t+1}; mu_{t+1}]).  ``calibration_inputs`` is jittable (it runs in
the seed-vmapped phase 2); ``calibration_metrics`` runs on the host (numpy/scipy) and gives:

* ``ece``: regression ECE over (transition, dim) pairs: sort by predicted variance, ``num_bins``
  (10) equal-count bins, ``sum_b (n_b / n) |mean_b(var) - mean_b(err)|``;
* ``unc_err_pearson`` / ``unc_err_spearman``: correlation across transitions of U_dyn (Eq. 14,
  the summed variances) with ``||zbar - z*||^2`` (Eq. 31/33);
* ``nll``: mean Gaussian NLL per dim ``0.5 (log(2 pi var) + err / var)``, var floored at 1e-6;
* ``ece_scaled``, ``nll_scaled``, ``variance_scale``: the same after one variance scale ``s =
  mean(err / var)`` (the NLL minimiser) fitted on the validation split (the "temperature scaling"
  the paper names as future work).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats as sps

VAR_FLOOR = 1e-6
NUM_BINS = 10


def ensemble_errors(members: jax.Array, target: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-dimension predicted variance and squared error of the mean: ``[..., D]`` each.

    ``members`` is ``[..., M, D]``, ``target`` ``[..., D]``.
    """
    mean = jnp.mean(members, axis=-2)
    var = jnp.mean((members - mean[..., None, :]) ** 2, axis=-2)
    err = (mean - target) ** 2
    return var, err


def _ece(var: np.ndarray, err: np.ndarray, num_bins: int = NUM_BINS) -> float:
    order = np.argsort(var, kind="stable")
    bins = np.array_split(order, num_bins)
    n = var.size
    return float(sum(len(b) / n * abs(var[b].mean() - err[b].mean()) for b in bins if len(b)))


def _nll(var: np.ndarray, err: np.ndarray) -> float:
    var = np.maximum(var, VAR_FLOOR)
    return float(np.mean(0.5 * (np.log(2 * np.pi * var) + err / var)))


def calibration_for_seed(var_t, err_t, mask_t, var_v=None, err_v=None, mask_v=None) -> dict:
    """Host-side metrics for one seed from ``[n, D]`` arrays and ``[n]`` validity masks."""
    m = np.asarray(mask_t, bool)
    var, err = np.asarray(var_t, np.float64)[m], np.asarray(err_t, np.float64)[m]
    out = {"ece": _ece(var.ravel(), err.ravel()), "nll": _nll(var, err)}
    u, e = var.sum(-1), err.sum(-1)
    if len(u) > 2 and np.std(u) > 0 and np.std(e) > 0:
        out["unc_err_pearson"] = float(sps.pearsonr(u, e).statistic)
        out["unc_err_spearman"] = float(sps.spearmanr(u, e).statistic)
    else:
        out["unc_err_pearson"] = out["unc_err_spearman"] = float("nan")
    if var_v is not None:
        mv = np.asarray(mask_v, bool)
        vv = np.maximum(np.asarray(var_v, np.float64)[mv], VAR_FLOOR)
        ev = np.asarray(err_v, np.float64)[mv]
        s = float(np.mean(ev / vv)) if vv.size else 1.0
        out["variance_scale"] = s
        out["ece_scaled"] = _ece((s * var).ravel(), err.ravel())
        out["nll_scaled"] = _nll(s * var, err)
    return out


def calibration_metrics(wm_metrics: dict) -> dict:
    """Per-seed calibration from the batched ``calib_*`` arrays of ``world_model_metrics``.

    Returns a dict of ``[num_seeds]`` arrays (``ece``, ``nll``, ``unc_err_pearson``,
    ``unc_err_spearman``, and the scaled variants when validation arrays are present).
    """
    if "calib_var" not in wm_metrics:
        return {}
    var = np.asarray(wm_metrics["calib_var"])
    seeds = var.shape[0]
    rows = []
    for i in range(seeds):
        args = [wm_metrics["calib_var"][i], wm_metrics["calib_err"][i], wm_metrics["calib_mask"][i]]
        if "calib_val_var" in wm_metrics:
            args += [
                wm_metrics["calib_val_var"][i],
                wm_metrics["calib_val_err"][i],
                wm_metrics["calib_val_mask"][i],
            ]
        rows.append(calibration_for_seed(*args))
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


def calibration_inputs(params, dataset, config) -> dict[str, jax.Array]:
    """Jittable: per-transition ``[n, D]`` predicted variance and squared error, test and val splits.

    Uses the latent mean z = [d; mu] as input and target, like ``world_model_metrics``.
    """
    from shwm_jax.core import data, pretrain, world_model

    out = {}
    for split, prefix in (("test", "calib_"), ("val", "calib_val_")):
        ds = data.split_episodes(dataset, split, config)
        (d, mu, _), (d1, mu1, _) = pretrain.encode_split(params, ds, config)
        z = jnp.concatenate([d, mu], axis=-1)
        target = jnp.concatenate([d1, mu1], axis=-1)
        members = world_model.predict_next(params, z, ds.action, config)
        var, err = ensemble_errors(members, target)
        out[prefix + "var"] = var.reshape(-1, var.shape[-1])
        out[prefix + "err"] = err.reshape(-1, err.shape[-1])
        out[prefix + "mask"] = ds.mask.reshape(-1)
    return out
