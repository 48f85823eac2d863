"""Greedy budgeted grouping: one rule shared by submission sharding and the fast engine's batching."""

from __future__ import annotations

from collections.abc import Iterable


def group_by_budget(costs: Iterable[int], budget: int) -> list[list[int]]:
    """Consecutive groups of positions whose summed costs stay within ``budget``; a group closes when the next item
    would exceed it, and an item that alone exceeds the budget gets a group of its own (never an empty group)."""
    groups: list[list[int]] = []
    current: list[int] = []
    total = 0
    for i, cost in enumerate(costs):
        if current and total + cost > budget:
            groups.append(current)
            current, total = [], 0
        current.append(i)
        total += cost
    if current:
        groups.append(current)
    return groups
