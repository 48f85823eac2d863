"""Stand-in stages for the ablation runner's own logic (which model, which evaluation, which cell), without training.

A module of its own (not inside a test file) so that the spawned processes of a side-by-side job can unpickle the
stages: ``tests/`` is on the children's ``sys.path`` as on the parent's.
"""

from __future__ import annotations

import hashlib
import textwrap
from pathlib import Path

import torch

from niva.jobs.ablation_types import DataSet, TrainedModel

SCENARIOS = [f"s{i:02d}" for i in range(8)]

# Miniature versions of the three shipped jobs: a tiny model (2 optimiser steps), the generator's tiny data, 2
# validation scenarios x 2 rollouts, the fast engine. ``{root}``: the folder the data and caches go to.
COMMON = """
seeds: [0]
data: {{source: synth, synth_dir: "{root}/synth", synth_profile: tiny, cache_dir: "{root}/cache",
        max_val_scenarios: 2, workers: 1}}
train: {{profile: tiny, max_steps: 2, batch_size: 2, device: cpu, tensorboard: false, torch_threads: 1}}
eval: {{rollouts: 2, engine: fast, device: cpu, warmup_scenarios: 0, torch_threads: 1}}
profiles: {{quick: {{}}}}
"""

GRIDS = {
    "neighbors": """
name: neighbors
grid: {{eval.n_map: [4, 8], eval.n_agent: [2]}}
report: {{metrics: [realism_meta_metric, min_ade, ms_per_scenario], published: neighbors,
          plot_x: eval.n_map, plot_series: eval.n_agent}}
""",
    "data_ratio": """
name: data_ratio
grid: {{train.data_ratio: [0.5, 1.0]}}
report: {{metrics: [realism_meta_metric, min_ade, kinematic_metrics, interactive_metrics, map_based_metrics],
          published: data_ratio, plot_metrics: [realism_meta_metric, min_ade]}}
""",
    "blocks": """
name: blocks
grid: {{train.n_blocks: [1, 2]}}
report: {{metrics: [realism_meta_metric, min_ade, num_parameters, peak_train_memory_mb], published: blocks}}
""",
}


def write_miniature_spec(job: str, root: Path) -> Path:
    """``root/<job>.yaml``: the miniature spec of ``job`` (a key of ``GRIDS``) with its data under ``root``."""
    path = Path(root) / f"{job}.yaml"
    path.write_text(textwrap.dedent(GRIDS[job] + COMMON).format(root=root))
    return path


def _value(*parts: object) -> float:
    """A fixed pseudo-random number in [0, 1) per key (the same in every process)."""
    return int(hashlib.sha256(repr(parts).encode()).hexdigest()[:8], 16) / 2**32


class FakeStages:
    """Training writes a checkpoint-shaped file (no weights) with a 3-point validation history; evaluation returns
    per-scenario figures that depend on the model and the cell. ``trained`` lists the trained cells (in the
    calling process: training runs in the job's threads)."""

    executor = None

    def __init__(self, root: Path):
        self.root = Path(root)
        self.trained: list[str] = []

    def prepare_data(self, spec) -> DataSet:
        return DataSet(train_paths=("train",), val_paths=("val",), manifest={"fake": True},
                       train_cache=str(self.root / "train_cache"), val_cache=str(self.root / "val_cache"))

    def train(self, spec, cell, data, out_dir) -> TrainedModel:
        self.trained.append(cell.key)
        path = Path(out_dir) / "last.pt"
        history = [{"step": s, "val_nll": -10.0 - s / 100} for s in (200, 400, 600)]
        torch.save({"model": {}, "config": {}, "history": history}, path)
        return TrainedModel(checkpoint=str(path), num_parameters=1000, peak_train_memory_mb=None,
                            memory_measure="fake", train_wall_s=1.0, info={"steps": 600})

    def probe_memory(self, spec, cell, data, out_dir) -> dict:
        return {"steps": spec.train.memory_probe_steps, "cpu": {"status": "ok", "peak_mb": 50.0}, "cuda": None}

    def evaluate(self, spec, cell, data, model, work_dir, *, fingerprint, force=False) -> dict:
        base = 0.5 + 0.1 * _value(model.checkpoint)
        eval_axes = sorted(cell.values("eval").items())
        per_scenario = {sid: {"realism_meta_metric": base + 0.05 * _value(sid) + 0.01 * _value(sid, eval_axes),
                              "min_ade": 2.0 + _value(sid, model.checkpoint), "ms_per_scenario": 10.0}
                        for sid in SCENARIOS}
        mean = sum(v["realism_meta_metric"] for v in per_scenario.values()) / len(SCENARIOS)
        return {"realism_meta_metric": mean, "min_ade": 2.5, "ms_per_scenario": 10.0, "cpu_ms_per_scenario": 9.0,
                "num_val_scenarios": len(SCENARIOS), "rollouts": spec.eval.rollouts, "engine": "fake",
                "metric_config": "2024", "per_scenario": per_scenario}
