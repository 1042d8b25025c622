"""Small shared helpers: dtype casting of params pytrees and matrix-exponential blocks."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl


def cast(tree, dtype):
    """Cast every floating leaf of a pytree to ``dtype`` (integer and bool leaves are kept)."""

    def one(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map(one, tree)


def expm_phi(A, s):
    """``(e^{A s}, ∫_0^s e^{A τ} dτ)`` from one ``expm([[A, I], [0, 0]] s)`` (top-right block).

    ``s`` may be a traced scalar (a delay fraction), so this stays inside the graph and can be
    batched and differentiated.
    """
    n = A.shape[0]
    M = jnp.zeros((2 * n, 2 * n), A.dtype)
    M = M.at[:n, :n].set(A).at[:n, n:].set(jnp.eye(n, dtype=A.dtype))
    E = jsl.expm(M * s)
    return E[:n, :n], E[:n, n:]


def expm_foh(M, s):
    """``(e^{M s}, Ψ0, Ψ1)`` with ``Ψ0 = ∫_0^s e^{M(s-σ)} dσ`` and ``Ψ1 = ∫_0^s e^{M(s-σ)} σ/s dσ``.

    These advance ``z' = M z + w(σ)`` over one step exactly when ``w`` is linear in σ
    (first-order hold): ``z(s) = e^{Ms} z(0) + Ψ0 w(0) + Ψ1 (w(s) - w(0))``.
    """
    q = M.shape[0]
    eye = jnp.eye(q, dtype=M.dtype)
    big = jnp.zeros((3 * q, 3 * q), M.dtype)
    big = big.at[:q, :q].set(M * s).at[:q, q:2 * q].set(eye * s).at[q:2 * q, 2 * q:].set(eye)
    E = jsl.expm(big)
    return E[:q, :q], E[:q, q:2 * q], E[:q, 2 * q:]


def pinv_left(B):
    """Left inverse ``(BᵀB)⁻¹Bᵀ`` (the seed's ``(AᵀA)⁻¹Aᵀ`` is a typo for this)."""
    return jnp.linalg.solve(B.T @ B, B.T)
