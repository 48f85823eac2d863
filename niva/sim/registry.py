"""Policy registry: ``get_policy(name, **kwargs)`` and ``available_policies()``.

Entries are ``"module:Class"`` strings, imported only when the policy is built, so listing policies never imports
PyTorch or a model; ``register_policy`` lets other packages add theirs.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from niva.errors import NivaError
from niva.sim.policy import Policy

_REGISTRY: dict[str, str] = {
    "constant-velocity": "niva.sim.baselines:ConstantVelocityPolicy",
    "log-replay": "niva.sim.baselines:LogReplayPolicy",
    "niva": "niva.sim.niva_policy:NivaPolicy",
    "niva-oracle-latents": "niva.sim.niva_policy:NivaOracleLatentsPolicy",
}
# Diagnostic policies: available by name, left out of "every policy" defaults (eval-val) because they read the log.
DIAGNOSTIC_POLICIES = frozenset({"niva-oracle-latents"})


class UnknownPolicyError(KeyError, NivaError):
    def __str__(self) -> str:  # KeyError quotes its message; say it plainly
        return str(self.args[0])


def register_policy(name: str, target: str) -> None:
    """Register ``name`` -> ``"package.module:ClassName"`` (a :class:`Policy` subclass)."""
    if ":" not in target:
        raise ValueError(f"policy target must be 'module:Class', got {target!r}")
    _REGISTRY[name] = target


def available_policies() -> list[str]:
    """Every registered policy, in registration order (nothing is imported until :func:`get_policy`)."""
    return list(_REGISTRY)


def get_policy(name: str, **kwargs: Any) -> Policy:
    """Build a policy by name. ``None`` kwargs are dropped; a kwarg the policy does not take is a clear error."""
    if name not in _REGISTRY:
        raise UnknownPolicyError(f"unknown policy {name!r}; available: {', '.join(available_policies())}")
    module_name, class_name = _REGISTRY[name].split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    params = inspect.signature(cls.__init__).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    unknown = [k for k in kwargs if k not in params] if not takes_any else []
    if unknown:
        accepted = [p for p in params if p not in ("self",)]
        raise TypeError(f"policy {name!r} does not take {', '.join(unknown)} "
                        f"(it takes: {', '.join(accepted) or 'nothing'})")
    policy = cls(**kwargs)
    if not isinstance(policy, Policy):
        raise TypeError(f"{_REGISTRY[name]} is not a niva.sim.policy.Policy")
    return policy
