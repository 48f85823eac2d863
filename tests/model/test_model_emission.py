"""The linear-Gaussian emission's closed forms against Monte-Carlo, brute force and torch.distributions."""

from __future__ import annotations

import numpy as np
import torch
from torch.distributions import Categorical, MultivariateNormal, Normal, kl_divergence

from niva.model.emission import LinearGaussianEmission, kl_categorical, kl_diag_gaussian_std_normal


def _emission(S=6, O=4, eps=0.05, seed=0):  # noqa: E741 (the spec's symbols: state S, observation O)
    torch.manual_seed(seed)
    em = LinearGaussianEmission(S, O, eps, bias=True).double()
    with torch.no_grad():
        em.A.weight.normal_()
        em.A.bias.normal_()
    mu = torch.randn(3, S, dtype=torch.float64)
    var = torch.rand(3, S, dtype=torch.float64) * 0.5 + 0.05
    return em, mu, var


def test_marginal_matches_monte_carlo():
    em, mu, var = _emission()
    g = torch.Generator().manual_seed(1)
    n = 200_000
    s = mu[0] + var[0].sqrt() * torch.randn(n, 6, generator=g, dtype=torch.float64)
    o = em.mean(s).detach() + em.eps * torch.randn(n, 4, generator=g, dtype=torch.float64)
    mean, L = em.marginal(mu[0], var[0])
    cov = L @ L.T
    assert torch.allclose(o.mean(0), mean.double(), atol=0.02)
    assert torch.allclose(torch.cov(o.T), cov.double(), atol=0.03, rtol=0.02)
    # emitting with the Cholesky factor reproduces the same distribution (spec section 7)
    em_o = em.sample(mu[0].expand(n, -1), var[0].expand(n, -1), torch.randn(n, 4, generator=g, dtype=torch.float64))
    assert torch.allclose(torch.cov(em_o.T.double()), cov.double(), atol=0.03, rtol=0.02)


def test_log_prob_matches_torch_distributions():
    em, mu, var = _emission()
    o = torch.randn(3, 4, dtype=torch.float64)
    W = em.A.weight
    cov = W @ torch.diag_embed(var) @ W.T + em.eps**2 * torch.eye(4, dtype=torch.float64)
    ref = MultivariateNormal(em.mean(mu), covariance_matrix=cov).log_prob(o)
    assert torch.allclose(em.log_prob(o, mu, var), ref, atol=1e-8)


def _brute_force_posterior(em, mu, var, o):
    """Condition the joint Gaussian of (s, o) on o, in numpy float64 with generic solves."""
    W = em.A.weight.detach().numpy()
    c = em.A.bias.detach().numpy()
    mu, var, o = mu.numpy(), var.numpy(), o.numpy()
    Sss = np.diag(var)
    Sso = Sss @ W.T
    Soo = W @ Sss @ W.T + em.eps**2 * np.eye(len(o))
    m = mu + Sso @ np.linalg.solve(Soo, o - (W @ mu + c))
    P = Sss - Sso @ np.linalg.solve(Soo, Sso.T)
    return m, P


def test_posterior_matches_brute_force_and_precision_form():
    em, mu, var = _emission()
    o = torch.randn(3, 4, dtype=torch.float64)
    with torch.no_grad():
        m_w, P_w = em.posterior(mu, var, o)
        m_p, P_p = em.posterior_precision_form(mu, var, o)
    for i in range(3):
        m_ref, P_ref = _brute_force_posterior(em, mu[i], var[i], o[i])
        assert np.allclose(m_w[i].double().numpy(), m_ref, atol=1e-4)
        assert np.allclose(P_w[i].double().numpy(), P_ref, atol=1e-4)
        assert np.allclose(m_p[i].numpy(), m_ref, atol=1e-6)
        assert np.allclose(P_p[i].numpy(), P_ref, atol=1e-6)
    # the posterior explains the observation: A m + c is close to o when eps is small
    assert torch.allclose(em.mean(m_p).detach(), o, atol=0.05)


def test_posterior_matches_monte_carlo_conditioning():
    """Rejection-free check: among samples of (s, o), regress s on o; the slope and residual covariance are the
    posterior gain and covariance."""
    em, mu, var = _emission(S=3, O=2, eps=0.3, seed=2)
    g = torch.Generator().manual_seed(3)
    n = 400_000
    s = mu[0] + var[0].sqrt() * torch.randn(n, 3, generator=g, dtype=torch.float64)
    o = em.mean(s).detach() + em.eps * torch.randn(n, 2, generator=g, dtype=torch.float64)
    X = torch.cat([o, torch.ones(n, 1, dtype=torch.float64)], 1)
    beta = torch.linalg.lstsq(X, s).solution  # E[s | o] = o @ beta[:2] + beta[2]
    resid = s - X @ beta
    o0 = torch.tensor([0.3, -0.2], dtype=torch.float64)
    with torch.no_grad():
        m, P = em.posterior(mu[0], var[0], o0)
    assert torch.allclose(m.double(), o0 @ beta[:2] + beta[2], atol=0.01)
    assert torch.allclose(P.double(), torch.cov(resid.T), atol=0.01)


def test_kl_terms_match_torch_distributions():
    g = torch.Generator().manual_seed(4)
    m = torch.randn(5, 16, generator=g)
    lv = torch.randn(5, 16, generator=g)
    ref = kl_divergence(Normal(m, (0.5 * lv).exp()), Normal(torch.zeros(16), torch.ones(16))).sum(-1)
    assert torch.allclose(kl_diag_gaussian_std_normal(m, lv), ref, atol=1e-5)
    q = torch.softmax(torch.randn(5, 6, generator=g), -1)
    q[0] = torch.tensor([1.0, 0, 0, 0, 0, 0])  # a one-hot q (hard EM) is handled (0 log 0 = 0)
    logits = torch.randn(6, generator=g)
    ref = kl_divergence(Categorical(probs=q), Categorical(logits=logits.expand(5, 6)))
    assert torch.allclose(kl_categorical(q, logits.expand(5, 6)), ref, atol=1e-5)
