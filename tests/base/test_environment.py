"""Import-time smoke test: torch, TensorFlow and the official sim-agents modules load together in one process.

Run in a subprocess so TensorFlow never loads into the pytest process itself (the rest of the suite must prove the
data and model layers work without it).
"""

from __future__ import annotations

import os
import subprocess
import sys

_CODE = """
import torch
import tensorflow as tf
from waymo_open_dataset.utils.sim_agents import submission_specs
from waymo_open_dataset.wdl_limited.sim_agents_metrics import metric_features, metrics
import numpy as np
t = torch.arange(6, dtype=torch.float32).reshape(2, 3)
assert np.array_equal(tf.convert_to_tensor(t.numpy()).numpy(), t.numpy())
assert submission_specs.get_submission_config(submission_specs.ChallengeType.SIM_AGENTS).n_rollouts == 32
assert callable(metric_features.compute_metric_features) and callable(metrics.compute_scenario_metrics_for_bundle)
print("ok", torch.__version__, tf.__version__, np.__version__)
"""


def test_torch_tensorflow_and_official_modules_import_together():
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", CUDA_VISIBLE_DEVICES="")
    proc = subprocess.run([sys.executable, "-c", _CODE], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert proc.stdout.startswith("ok "), proc.stdout
