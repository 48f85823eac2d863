"""The weak intention labels of ``NivaConfig.intention_labels="lane_graph"``: read off the lane graph, carried by
``FeatureDataset(labels=True)`` through ``collate`` into ``NivaBatch.intention_label``."""

from __future__ import annotations

import numpy as np
import torch
from synth_fixtures import TEMPLATES, tiny_scenario

from niva.data.features import FeatureDataset, collate
from niva.data.lane_graph import LABELLED_TYPES, MANOEUVRES, labelled_tracks, manoeuvre_labels
from niva.data.scenario import scenario_from_proto
from niva.model.config import NivaConfig


def _scenes(n: int = 8):
    out = []
    for i in range(n):
        proto, rows = tiny_scenario(i, template=TEMPLATES[i % len(TEMPLATES)], seed=3, split="training")
        out.append((scenario_from_proto(proto), {int(r["object_id"]): r["intention"] for r in rows}))
    return out


def test_labels_name_the_true_manoeuvre_of_most_labelled_agents():
    agree = labelled = unlabelled_kinds = 0
    for arr, truth in _scenes():
        tracks = np.arange(arr.tracks.num_tracks)
        labels = manoeuvre_labels(arr, tracks)
        eligible = set(labelled_tracks(arr).tolist())
        for t, k in zip(tracks, labels):
            if t not in eligible:  # pedestrians, short futures: never labelled
                assert k == -1
                unlabelled_kinds += arr.tracks.object_type[t] not in LABELLED_TYPES
                continue
            if k >= 0:
                labelled += 1
                agree += MANOEUVRES[k] == truth[int(arr.tracks.object_id[t])]
    assert labelled >= 20 and unlabelled_kinds > 0
    assert agree / labelled >= 0.75  # the classifier reads the logged futures as their true intention (87 % at scale)


def test_the_labels_follow_the_kept_agents_through_features_and_collate():
    arrs = [a for a, _ in _scenes(2)]
    cfg = NivaConfig.profile("tiny").replace(max_agents=6)
    plain = FeatureDataset(arrs, cfg)
    labelled = FeatureDataset(arrs, cfg, labels=True)
    assert plain[0].intention_label is None and collate([plain[0], plain[1]]).intention_label is None
    scenes = [labelled[0], labelled[1]]
    for arr, scene in zip(arrs, scenes):  # the label of each kept track, in the kept order
        np.testing.assert_array_equal(scene.intention_label, manoeuvre_labels(arr, scene.track_index))
    batch = collate(scenes)
    N = batch.agent_mask.shape[1]
    assert batch.intention_label.shape == (2, N) and batch.intention_label.dtype == torch.int64
    assert (batch.intention_label[~batch.agent_mask] == -1).all()  # padding has no label
    picked = batch.select_agents(torch.tensor([[1, 0], [0, 1]]))
    assert picked.intention_label[0].tolist() == batch.intention_label[0, [1, 0]].tolist()
    assert batch.repeat(3).intention_label.shape == (6, N)
