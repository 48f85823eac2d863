"""Control of NIVA's two latent factors: the intention ``z`` (which of K manoeuvres) and the style ``b`` (how).

What a black-box simulator cannot offer: fix per agent the intention index and the style vector, or a *scalar*
aggressiveness along a learned direction of style space, and "same driver, other intention" / "same intention,
more aggressive": infer ``q(b)`` and ``q(z)`` from an observed trajectory, then resimulate with one factor changed.

The aggressiveness direction (:func:`fit_style_direction`): for vehicles of training scenarios with at least
``min_future_steps`` logged future steps, regress the mean logged speed over the future on the recognition
model's ``q(b)`` mean (ridge, on the agents of every other scenario), and take the unit vector ``u`` of the
coefficients, signed so that larger values mean faster. Because ``b ~ N(0, I)`` a priori, ``s = b . u`` is in prior
standard deviations: ``s = +2`` is a driver more aggressive than ~98 % of the population along the direction that best
predicts speed.
The fit reports how well it predicts on the held-out scenarios (correlation of ``s`` with mean speed), and - on the
project's synthetic data, whose ``latents/*.parquet`` sidecar holds each agent's true generating style - how well
``s`` correlates with that true style. These figures are stored with the direction (JSON beside the checkpoint).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from niva.data.features import NivaBatch, collate, scene_features
from niva.sim.sampler import Controls

log = logging.getLogger(__name__)

VEHICLE = 1


# ================================================================================================ inference


@dataclass
class InferredFactors:
    """``q(b) = N(style_mean, diag exp(style_log_var))`` [B, N, Sb] and ``q(z)`` = ``intention_probs`` [B, N, K]
    of every agent of a batch, from its whole observed trajectory."""

    style_mean: torch.Tensor
    style_log_var: torch.Tensor
    intention_probs: torch.Tensor

    @property
    def intention(self) -> torch.Tensor:
        """The most likely intention per agent [B, N] (the E-step's k*)."""
        return self.intention_probs.argmax(-1)

    def controls(self) -> Controls:
        """Every agent replayed with its inferred factors: ``z = argmax q(z)``, ``b = E q(b)``."""
        return Controls(intention=self.intention.clone(), style=self.style_mean.clone())


@torch.no_grad()
def infer_factors(model, batch: NivaBatch) -> InferredFactors:
    """Recognition ``q(b)`` and E-step ``q(z)`` from the observed trajectories in ``batch`` (history + future).
    A batch that carries weak intention labels (``NivaBatch.intention_label``, ``features.attach_intention_labels``)
    gets the posterior the model trained with (``Niva.infer_intention``: a labelled agent's code is its
    manoeuvre's); without labels, or for a model trained without them, the E-step alone."""
    was = model.training
    model.eval()
    try:
        mean, log_var = model.infer_style(batch)
        probs = model.infer_intention(batch)
    finally:
        model.train(was)
    return InferredFactors(mean, log_var, probs)


def change_factor(controls: Controls, scene: int, agent: int, *, intention: int | None = None,
                  style: torch.Tensor | np.ndarray | None = None) -> Controls:
    """A copy of ``controls`` with one agent's intention and/or style replaced (everything else unchanged)."""
    z = controls.intention.clone() if controls.intention is not None else None
    b = controls.style.clone() if controls.style is not None else None
    mask = controls.style_mask.clone() if controls.style_mask is not None else None
    if intention is not None:
        if z is None:
            raise ValueError("controls have no intention to change")
        z[scene, agent] = int(intention)
    if style is not None:
        if b is None:
            raise ValueError("controls have no style to change")
        b[scene, agent] = torch.as_tensor(style, dtype=b.dtype)
        if mask is not None:
            mask[scene, agent] = True
    return Controls(intention=z, style=b, style_mask=mask)


# ================================================================================================ aggressiveness


@dataclass
class StyleDirection:
    """A unit vector ``u`` in style space read as "aggressiveness" (see the module docstring), with its figures."""

    direction: list[float]
    n_agents: int  # agents the fit used (both halves)
    speed_per_unit: float  # m/s of mean future speed per unit of s = b . u (least squares on the fit half)
    corr_speed_fit: float  # correlation of s with mean speed, fit half
    corr_speed_heldout: float  # ... held-out half (the honest figure)
    corr_true_style: float | None = None  # correlation of s with the synthetic generator's true style (if known)
    corr_target_true_style: float | None = None  # ... of the regression target itself (how good a proxy it is)
    n_true_style: int = 0
    source: str = ""
    notes: dict = field(default_factory=dict)
    checkpoint_sha256: str | None = None  # of the checkpoint it was fitted for (a retrained model refits)

    @property
    def vector(self) -> np.ndarray:
        return np.asarray(self.direction, np.float32)

    def style(self, s: float) -> np.ndarray:
        """The style vector ``s * u`` (a driver average in every other respect)."""
        return float(s) * self.vector

    def set_aggressiveness(self, b: torch.Tensor, s: float | torch.Tensor) -> torch.Tensor:
        """``b`` with its component along ``u`` set to ``s`` (the rest of the driver kept): ``b + (s - b.u) u``."""
        u = torch.as_tensor(self.vector, dtype=b.dtype, device=b.device)
        s = torch.as_tensor(s, dtype=b.dtype, device=b.device)
        return b + (s - (b * u).sum(-1))[..., None] * u

    def save(self, path: str | os.PathLike) -> Path:
        from niva.atomic import atomic_write_text

        return atomic_write_text(path, json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> "StyleDirection":
        return cls(**json.loads(Path(path).read_text()))


def direction_path(checkpoint: str | os.PathLike) -> Path:
    """Where the aggressiveness direction of a checkpoint is kept (beside it)."""
    p = Path(checkpoint)
    return p.with_name(p.stem + ".style_direction.json")


def file_sha256(path: str | os.PathLike) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 3 or a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def _future_mean_speed(batch: NivaBatch, current: int, dt: float, min_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean speed over the logged future per agent [B, N] and whether it has enough valid future steps."""
    pose = batch.pose[:, :, current:, :2].numpy()
    valid = batch.valid[:, :, current:].numpy()
    step = np.linalg.norm(np.diff(pose, axis=2), axis=-1) / dt
    ok = valid[:, :, 1:] & valid[:, :, :-1]
    n = ok.sum(-1)
    speed = np.where(n > 0, (step * ok).sum(-1) / np.maximum(n, 1), np.nan)
    return speed, n >= min_steps


def _true_styles(latents_dir: Path | None) -> dict[tuple[str, int], float]:
    if latents_dir is None or not latents_dir.is_dir():
        return {}
    import pandas as pd

    out: dict[tuple[str, int], float] = {}
    for f in sorted(latents_dir.glob("*.parquet")):
        df = pd.read_parquet(f, columns=["scenario_id", "object_id", "style"])
        out.update({(str(s), int(o)): float(v) for s, o, v in zip(df.scenario_id, df.object_id, df["style"])})
    return out


@torch.no_grad()
def fit_style_direction(model, scenarios: Iterable, *, max_scenarios: int = 200, batch_size: int = 8,
                        min_future_steps: int = 40, ridge: float = 1e-2, latents_dir: str | os.PathLike | None = None,
                        source: str = "", progress: bool = False) -> StyleDirection:
    """Fit the aggressiveness direction on ``scenarios`` (``ScenarioArrays`` with logged futures; see module doc).

    ``latents_dir``: the synthetic data set's ``latents/`` folder (true styles), optional.
    """
    cfg = model.cfg
    device = next(model.parameters()).device
    xs, ys, keys, scene_no = [], [], [], []
    chunk: list = []
    seen = [0]

    def flush():
        if not chunk:
            return
        scenes = [scene_features(a, cfg) for a in chunk]
        batch = collate(scenes)
        q = infer_factors(model, batch.to(device))
        speed, ok = _future_mean_speed(batch, cfg.current_index, cfg.dt, min_future_steps)
        ok &= (batch.agent_type.numpy() == VEHICLE) & batch.agent_mask.numpy()
        mean = q.style_mean.float().cpu().numpy()
        for b, scene in enumerate(scenes):
            arr = chunk[b]
            for j in np.flatnonzero(ok[b]):
                xs.append(mean[b, j])
                ys.append(speed[b, j])
                keys.append((arr.scenario_id, int(arr.tracks.object_id[scene.track_index[j]])))
                scene_no.append(seen[0] + b)
        seen[0] += len(chunk)
        chunk.clear()

    it = scenarios
    if progress:
        from niva.progress import progress_bar

        it = progress_bar(scenarios, total=max_scenarios, desc="style direction", unit="scenario")
    for k, arr in enumerate(it):
        if k >= max_scenarios:
            break
        chunk.append(arr)
        if len(chunk) >= batch_size:
            flush()
    flush()
    if len(xs) < 8:
        raise ValueError(f"only {len(xs)} vehicles with >= {min_future_steps} logged future steps: too few to fit "
                         "an aggressiveness direction (give more scenarios with futures, e.g. the training split)")
    X = np.asarray(xs, np.float64)
    y = np.asarray(ys, np.float64)
    fit = np.asarray(scene_no) % 2 == 0  # halves by scenario, so no scene contributes to both
    if fit.all() or not fit.any():
        raise ValueError("the aggressiveness fit needs vehicles from at least two scenarios")
    Xf, yf = X[fit], y[fit]
    xm, ym = Xf.mean(0), yf.mean()
    A = (Xf - xm).T @ (Xf - xm) + ridge * len(yf) * np.eye(X.shape[1])
    w = np.linalg.solve(A, (Xf - xm).T @ (yf - ym))
    u = w / max(np.linalg.norm(w), 1e-12)
    s = X @ u
    slope = float(np.polyfit(s[fit], y[fit], 1)[0]) if fit.sum() > 2 else float("nan")
    truth = _true_styles(Path(latents_dir) if latents_dir else None)
    paired = [(si, yi, truth[k]) for si, yi, k in zip(s, y, keys) if k in truth]
    P = np.array(paired, np.float64).reshape(-1, 3)
    corr_true = _corr(P[:, 0], P[:, 2]) if paired else None
    corr_target = _corr(P[:, 1], P[:, 2]) if paired else None
    return StyleDirection(
        direction=[float(v) for v in u], n_agents=len(y), speed_per_unit=slope,
        corr_speed_fit=_corr(s[fit], y[fit]), corr_speed_heldout=_corr(s[~fit], y[~fit]),
        corr_true_style=corr_true, corr_target_true_style=corr_target, n_true_style=len(paired), source=source,
        notes={"min_future_steps": min_future_steps, "ridge": ridge, "agent_type": "vehicle",
               "target": "mean logged speed over the future steps (m/s)", "style_dim": int(X.shape[1])},
    )


# ================================================================================================ CLI helpers


def parse_per_agent(text: str | None, cast=float) -> dict[int | None, float]:
    """``"2"`` -> every agent; ``"101=2,205=0"`` -> per object id. Returns {object_id or None: value}."""
    if text is None or str(text).strip() == "":
        return {}
    out: dict[int | None, float] = {}
    for part in str(text).split(","):
        part = part.strip()
        if "=" in part:
            k, v = part.split("=", 1)
            out[int(k)] = cast(v)
        else:
            out[None] = cast(part)
    return out


def agent_controls(batch: NivaBatch, object_ids: Sequence[Sequence[int]], model, *,
                   intention: dict | None = None, aggressiveness: dict | None = None,
                   direction: StyleDirection | None = None) -> Controls | None:
    """Per-agent :class:`Controls` for a model batch from CLI-style maps {object_id or None (all): value}.

    ``object_ids[b][j]``: the object id of model row ``j`` of scene ``b``. Agents not named keep their prior draws.
    """
    intention = intention or {}
    aggressiveness = aggressiveness or {}
    if not intention and not aggressiveness:
        return None
    B, N = batch.agent_mask.shape
    z = torch.full((B, N), -1, dtype=torch.long)
    b = torch.zeros(B, N, model.cfg.style_dim)
    mask = torch.zeros(B, N, dtype=torch.bool)
    if aggressiveness and direction is None:
        raise ValueError("aggressiveness needs a style direction (see niva.sim.control.fit_style_direction)")
    K = model.cfg.num_intentions
    for s in range(B):
        for j, oid in enumerate(object_ids[s]):
            if not bool(batch.agent_mask[s, j]):
                continue
            k = intention.get(int(oid), intention.get(None))
            if k is not None:
                if not 0 <= int(k) < K:
                    raise ValueError(f"intention {k} for object {oid}: the model has K = {K} intentions (0..{K - 1})")
                z[s, j] = int(k)
            a = aggressiveness.get(int(oid), aggressiveness.get(None))
            if a is not None:
                b[s, j] = torch.from_numpy(direction.style(a))
                mask[s, j] = True
    return Controls(intention=z, style=b, style_mask=mask)


def training_scenarios(data: str | os.PathLike = "data/synth", split: str = "training"):
    """``ScenarioArrays`` of a data set split (WOMD layout: ``DATA/<split>/*.tfrecord-*``)."""
    from niva.data.scenario import scenario_from_proto
    from niva.data.womd import read_scenarios, split_glob

    for proto in read_scenarios(split_glob(data, split)):
        yield scenario_from_proto(proto)


def _format_corr(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def ensure_style_direction(model, checkpoint: str | os.PathLike | None, data: str | os.PathLike = "data/synth",
                           max_scenarios: int = 100, progress: bool = True) -> StyleDirection:
    """The checkpoint's aggressiveness direction: loaded from beside it, else fitted on ``data``'s training split
    (latents sidecar used when present) and saved there (the fit takes seconds to a minute on CPU)."""
    path = direction_path(checkpoint) if checkpoint else None
    digest = file_sha256(checkpoint) if checkpoint else None
    if path is not None and path.is_file():
        stored = StyleDirection.load(path)
        if stored.checkpoint_sha256 == digest:
            return stored
        if progress:
            log.info("style direction: %s was fitted for another version of %s; refitting", path, checkpoint)
    latents = Path(data) / "latents"
    direction = fit_style_direction(model, training_scenarios(data), max_scenarios=max_scenarios,
                                    latents_dir=latents if latents.is_dir() else None,
                                    source=f"{data} training split, first {max_scenarios} scenarios", progress=progress)
    direction.checkpoint_sha256 = digest
    if path is not None:
        direction.save(path)
    if progress:
        log.info("style direction: %d vehicles; corr(s, mean speed) held-out %.3f; corr(s, true style) %s (the speed "
                 "target itself vs true style: %s)%s", direction.n_agents, direction.corr_speed_heldout,
                 _format_corr(direction.corr_true_style), _format_corr(direction.corr_target_true_style),
                 f"; saved {path}" if path else "")
    return direction
