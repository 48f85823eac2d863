"""Linear-Gaussian emission ``p(o | s) = N(A s + c, eps^2 I)`` and its closed forms (spec section 5).

With ``s ~ N(mu, diag(sigma^2))`` (latent width ``S``, observation width ``O`` = 4):

- marginal:  ``p(o) = N(A mu + c, Sigma_o)``, ``Sigma_o = A diag(sigma^2) A^T + eps^2 I`` (O x O),
- posterior: ``p(s | o) = N(P [A^T (o - c) / eps^2 + mu / sigma^2], P)``, ``P = (diag(1/sigma^2) + A^T A / eps^2)^-1``.

Everything goes through Cholesky factors and triangular solves; no matrix is inverted explicitly. The posterior
has two equivalent routes: the spec's precision form (an S x S Cholesky) and the Woodbury form (an O x O Cholesky
of ``Sigma_o``, much cheaper for S = 128 >> O = 4); the tests hold them to each other and to brute force.
Observations here are *normalised* actions (``actions / action_scale``); ``log_jacobian`` converts densities to
physical units.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

LOG_2PI = math.log(2 * math.pi)


def _hp(x: torch.Tensor) -> torch.Tensor:
    """At least float32 (half-precision inputs under autocast are promoted; float64 stays float64)."""
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


class LinearGaussianEmission(nn.Module):
    def __init__(self, latent_dim: int, obs_dim: int, eps: float, bias: bool = True):
        super().__init__()
        self.A = nn.Linear(latent_dim, obs_dim, bias=bias)
        self.eps = float(eps)
        self.obs_dim = obs_dim

    # ------------------------------------------------------------------------------------------- marginal
    def mean(self, mu: torch.Tensor) -> torch.Tensor:
        """``A mu + c`` [..., O] (in at least float32)."""
        mu = _hp(mu)
        bias = None if self.A.bias is None else self.A.bias.to(mu.dtype)
        return torch.nn.functional.linear(mu, self.A.weight.to(mu.dtype), bias)

    def covariance(self, var: torch.Tensor) -> torch.Tensor:
        """``A diag(var) A^T + eps^2 I`` [..., O, O] (computed in float32 even under autocast)."""
        var = _hp(var)
        W = self.A.weight.to(var.dtype)  # [O, S]
        cov = torch.einsum("os,...s,ps->...op", W, var, W)
        eye = torch.eye(self.obs_dim, device=var.device, dtype=cov.dtype)
        return cov + (self.eps**2) * eye

    def marginal(self, mu: torch.Tensor, var: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean [..., O], L [..., O, O])`` with ``L L^T = Sigma_o`` (the sampler emits ``mean + L nu``)."""
        return self.mean(mu), torch.linalg.cholesky(self.covariance(var))

    def log_prob(self, o: torch.Tensor, mu: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
        """``log N(o; A mu + c, Sigma_o)`` [...] via the Cholesky factor."""
        mean, L = self.marginal(mu, var)
        return gaussian_log_prob_chol(_hp(o).to(mean.dtype), mean, L)

    def sample(self, mu: torch.Tensor, var: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """``o = A mu + c + L nu`` for a standard-normal ``noise`` [..., O] (spec section 7)."""
        mean, L = self.marginal(mu, var)
        return mean + (L @ noise.to(L.dtype)[..., None])[..., 0]

    # ------------------------------------------------------------------------------------------- posterior
    def posterior(self, mu: torch.Tensor, var: torch.Tensor, o: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``p(s | o) = N(m, P)``: ``(m [..., S], P [..., S, S])`` by the Woodbury identity with the O x O Cholesky
        of ``Sigma_o``: ``m = mu + K (o - A mu - c)``, ``P = diag(var) - K A diag(var)``,
        ``K = diag(var) A^T Sigma_o^-1`` (applied with ``cholesky_solve``)."""
        mu, var = _hp(mu), _hp(var)
        o = o.to(mu.dtype)
        W = self.A.weight.to(mu.dtype)
        L = torch.linalg.cholesky(self.covariance(var))
        resid = o - self.mean(mu)
        VAt = var[..., :, None] * W.T  # [..., S, O] = diag(var) A^T
        # Sigma_o^-1 (A diag(var)) as a solve: X = cholesky_solve(A diag(var), L)  [..., O, S]
        X = torch.cholesky_solve(VAt.transpose(-1, -2), L)
        m = mu + (VAt @ torch.cholesky_solve(resid[..., None], L))[..., 0]
        P = torch.diag_embed(var) - VAt @ X
        return m, 0.5 * (P + P.transpose(-1, -2))

    def posterior_precision_form(self, mu: torch.Tensor, var: torch.Tensor,
                                 o: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The spec's form: ``Lambda = diag(1/var) + A^T A / eps^2 = U U^T``, ``m = Lambda^-1 [A^T (o-c) / eps^2 +
        mu / var]`` and ``P = Lambda^-1``, both by ``cholesky_solve`` (an S x S factorisation; float64 inside)."""
        W = self.A.weight.double()
        c = self.A.bias.double() if self.A.bias is not None else 0.0
        mu, var, o = mu.double(), var.double(), o.double()
        lam = torch.diag_embed(1.0 / var) + (W.T @ W) / self.eps**2
        U = torch.linalg.cholesky(lam)
        rhs = ((o - c) @ W) / self.eps**2 + mu / var
        m = torch.cholesky_solve(rhs[..., None], U)[..., 0]
        eye = torch.eye(var.shape[-1], dtype=lam.dtype, device=lam.device).expand_as(lam)
        P = torch.cholesky_solve(eye, U)
        return m, P


def gaussian_log_prob_chol(x: torch.Tensor, mean: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """``log N(x; mean, L L^T)`` [...] with one triangular solve."""
    diff = (x - mean)[..., None]
    w = torch.linalg.solve_triangular(L, diff, upper=False)[..., 0]
    half_logdet = torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (w * w).sum(-1) - half_logdet - 0.5 * x.shape[-1] * LOG_2PI


def kl_diag_gaussian_std_normal(mean: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """``KL(N(mean, diag(exp(log_var))) || N(0, I))`` summed over the last dim."""
    return 0.5 * (mean.pow(2) + log_var.exp() - 1.0 - log_var).sum(-1)


def kl_categorical(q_probs: torch.Tensor, p_logits: torch.Tensor) -> torch.Tensor:
    """``KL(q || p)`` over the last dim for probabilities ``q`` and logits of ``p`` (0 log 0 = 0)."""
    log_p = torch.log_softmax(p_logits, dim=-1)
    log_q = torch.log(q_probs.clamp_min(1e-30))
    return torch.where(q_probs > 0, q_probs * (log_q - log_p), torch.zeros_like(q_probs)).sum(-1)
