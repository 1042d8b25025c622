"""Small shared helpers: dtype casting of params pytrees, matrix-exponential blocks, and one
batched exponential for a whole discretisation (:func:`pooled_expm`)."""
from __future__ import annotations

import functools
import threading
import weakref

import jax
import jax.numpy as jnp
from jax.extend.core import Var


def cast(tree, dtype):
    """Cast every floating leaf of a pytree to ``dtype`` (integer and bool leaves are kept)."""

    def one(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map(one, tree)


# Higham (2005), "The scaling and squaring method for the matrix exponential revisited":
# the [13/13] Padé approximant is accurate to double round-off for ||A||_1 <= theta_13.
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
           129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
           40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152


def _mm(a, b):
    """Product of two small matrices as one multiply-and-sum: XLA CPU runs a batched ``dot``
    of tiny matrices one matrix at a time, an elementwise kernel runs them all at once."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _solve_small(A, B):
    """``A⁻¹ B`` for a small square ``A`` by Gauss-Jordan elimination with partial pivoting,
    elementwise only (no LAPACK call per matrix): unrolled over the (static) size up to
    :data:`_UNROLL`, a ``fori_loop`` over the columns beyond (the same operations, one
    column's program compiled instead of ``q``)."""
    q = A.shape[-1]
    M = jnp.concatenate([A, B], axis=-1)
    rows = jnp.arange(q)

    def column(j, M):
        col = jax.lax.dynamic_index_in_dim(M, j, axis=1, keepdims=False)
        p = jnp.argmax(jnp.where(rows >= j, jnp.abs(col), -1.0))
        rj = jax.lax.dynamic_index_in_dim(M, j, axis=0, keepdims=False)
        rp = jnp.sum(jnp.where((rows == p)[:, None], M, 0.0), axis=0)
        M = jnp.where((rows == j)[:, None], rp[None], jnp.where((rows == p)[:, None], rj[None], M))
        mj = jax.lax.dynamic_index_in_dim(M, j, axis=0, keepdims=False)
        pivot_row = (mj / mj[j])[None]
        colj = jax.lax.dynamic_slice_in_dim(M, j, 1, axis=1)
        return jnp.where((rows == j)[:, None], pivot_row, M - colj * pivot_row)

    if q > _UNROLL:
        return jax.lax.fori_loop(0, q, column, M)[:, q:]
    for j in range(q):
        M = column(j, M)
    return M[:, q:]


_UNROLL = 3


def expm(M, max_squarings: int = 16):
    """``e^M`` of a small square matrix: scaling and squaring with the [13/13] Padé approximant
    (Higham 2005), the algorithm of ``scipy.linalg.expm`` and ``jax.scipy.linalg.expm`` at
    their highest order, for every norm. Built from elementwise kernels only: JAX's ``expm``
    under ``vmap`` evaluates all five Padé orders and runs its products as batched ``dot``
    calls, one tiny matrix at a time on XLA CPU; this one is a fixed set of elementwise
    kernels over the batch. Squarings: a static ``max_squarings`` (as JAX's), each
    applied where needed; NaN beyond it (as JAX's). Reverse-differentiable (no traced bound).
    """
    q = M.shape[-1]
    norm = jnp.max(jnp.sum(jnp.abs(M), axis=-2), axis=-1)
    need = jnp.maximum(0.0, jnp.ceil(jnp.log2(norm / _THETA13)))
    n_sq = jnp.where(jnp.isfinite(need), need, 0.0).astype(jnp.int32)
    A = jnp.ldexp(M, -jnp.minimum(n_sq, max_squarings))
    eye = jnp.eye(q, dtype=M.dtype)
    b = _PADE13
    A2 = _mm(A, A)
    A4 = _mm(A2, A2)
    A6 = _mm(A4, A2)
    U = _mm(A, _mm(A6, b[13] * A6 + b[11] * A4 + b[9] * A2)
            + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * eye)
    V = _mm(A6, b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 \
        + b[0] * eye
    R = _solve_small(V - U, V + U)

    def square(R, i):
        return jnp.where(i < n_sq, _mm(R, R), R), None

    R, _ = jax.lax.scan(square, R, jnp.arange(max_squarings, dtype=jnp.int32))
    return jnp.where(n_sq > max_squarings, jnp.nan, R)


# -- one batched exponential for a whole discretisation ------------------------------------
#
# A loop's discretisation asks for a handful of small exponentials (the plant's, the
# predictor's, the observer's, each at a few horizons). Compiled one by one, each is a
# program of its own (about 25 kernels on XLA CPU). ``pooled_expm(fn)`` traces ``fn`` first
# with a recorder: :func:`expm_phi`, :func:`expm_phis` and :func:`expm_foh` keep the matrix
# they are asked to exponentiate and answer zeros (that pass's outputs are discarded: dead
# code, which XLA removes). Every recorded matrix is padded with zeros to the largest size
# and all of them go through ONE ``vmap``ped :func:`expm`; ``fn`` is traced again and each
# call gets its block of the result. ``exp([[M, 0], [0, 0]]) = [[exp(M), 0], [0, I]]``: the
# padding adds exact zeros to every product, norm and elimination step, so the scaling and
# the Padé approximant are the same; only the order in which XLA CPU sums a longer product
# can differ (measured: from 8 terms on), so the blocks equal the separate calls to round-off
# (a few units in the last place; tested to 1e-14), bit for bit in the scalar loops measured
# (a 2-state loop's metrics moved in the 13th digit). Where an exponential's argument depends
# on an earlier exponential's result, the recorder's zeros would have been exponentiated: that
# is found beforehand from ``fn``'s jaxpr (one more abstract trace) and ``fn`` then runs
# unpooled.

_POOLS = threading.local()


def _active_pool():
    stack = getattr(_POOLS, "stack", None)
    return stack[-1] if stack else None


class _Pool:
    """Recorder (``results is None``: answers zeros) or replayer (answers the ``i``-th
    result to the ``i``-th request); both keep every request in ``requests``."""

    def __init__(self, results=None):
        self.requests, self.results = [], results

    def request(self, Ms):
        """``expm`` of each of the ``(b, k, k)`` matrices ``Ms``."""
        i = len(self.requests)
        self.requests.append(Ms)
        if self.results is None:
            return jnp.zeros_like(Ms)
        if i >= len(self.results) or self.results[i].shape != Ms.shape:
            raise RuntimeError("pooled_expm: the function asked for other exponentials on "
                               "its second trace (it must be deterministic at trace time)")
        return self.results[i]

    def __enter__(self):
        if not hasattr(_POOLS, "stack"):
            _POOLS.stack = []
        _POOLS.stack.append(self)
        return self

    def __exit__(self, *exc):
        _POOLS.stack.pop()


_CHAINED = weakref.WeakKeyDictionary()  # fn -> {(structure, shapes): verdict}


def _chained(fn, args, kwargs, requests) -> bool:
    """Whether an exponential's argument in ``fn`` depends on an earlier one's result: from
    the jaxpr of ``fn`` with the results as inputs (an equation that reads a result taints
    all its outputs: conservative). Unanalysable counts as chained. Kept per function and
    argument structure (a loop's scenario and free-loop discretisations ask it twice)."""
    leaves, tdef = jax.tree_util.tree_flatten((args, kwargs))
    is_arr = [isinstance(x, (jax.Array, jax.core.Tracer)) or hasattr(x, "__array__")
              for x in leaves]
    avals = [jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x))
             for x, a in zip(leaves, is_arr) if a]
    try:
        memo = _CHAINED.setdefault(fn, {})
        key = (tdef, tuple((a.shape, str(a.dtype)) for a in avals),
               tuple((r.shape, str(r.dtype)) for r in requests),
               tuple(None if a else x for x, a in zip(leaves, is_arr)))
        hash(key)
    except TypeError:  # not weak-referenceable or an unhashable static leaf: no memo
        memo, key = {}, None
    if key in memo:
        return memo[key]
    memo[key] = verdict = _chained_jaxpr(fn, leaves, tdef, is_arr, avals, requests)
    return verdict


def _chained_jaxpr(fn, leaves, tdef, is_arr, avals, requests) -> bool:
    """:func:`_chained`'s analysis (``fn`` traced abstractly once more)."""

    def probe(arr_leaves, results):
        it = iter(arr_leaves)
        a_, k_ = jax.tree_util.tree_unflatten(tdef, [next(it) if a else x
                                                     for x, a in zip(leaves, is_arr)])
        with _Pool(list(results)) as rep:
            fn(*a_, **k_)
        return rep.requests

    try:
        jaxpr = jax.make_jaxpr(probe)(avals, [jax.ShapeDtypeStruct(r.shape, r.dtype)
                                              for r in requests]).jaxpr
    except Exception:  # noqa: BLE001 - cannot be analysed: run unpooled
        return True
    tainted = set(jaxpr.invars[len(avals):])
    for eqn in jaxpr.eqns:
        if any(isinstance(v, Var) and v in tainted for v in eqn.invars):
            tainted.update(eqn.outvars)
    return any(isinstance(v, Var) and v in tainted for v in jaxpr.outvars)


def _pad(M, K: int):
    k = M.shape[-1]
    return jnp.pad(M, ((0, 0), (0, K - k), (0, K - k)))


def pooled_expm(fn):
    """``fn`` with all the exponentials it asks of :func:`expm_phi`, :func:`expm_phis` and
    :func:`expm_foh` computed as one batched :func:`expm` per dtype, every matrix padded with
    zeros to the largest: the same numbers to round-off (see above), one exponential's program
    compiled instead of one per call. ``fn`` must be deterministic at trace time (it is traced
    up to three times); where one exponential's argument depends on another's result it runs
    as it is."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        with _Pool() as rec:
            fn(*args, **kwargs)
        reqs = rec.requests
        groups: dict = {}
        for i, r in enumerate(reqs):
            groups.setdefault(jnp.result_type(r), []).append(i)
        if len(groups) == len(reqs) or _chained(fn, args, kwargs, reqs):
            return fn(*args, **kwargs)  # nothing to share, or it cannot be pooled
        results = [None] * len(reqs)
        for idx in groups.values():
            K = max(reqs[i].shape[-1] for i in idx)
            E = jax.vmap(expm)(jnp.concatenate([_pad(reqs[i], K) for i in idx]))
            o = 0
            for i in idx:
                b, k = reqs[i].shape[0], reqs[i].shape[-1]
                results[i] = E[o:o + b, :k, :k]
                o += b
        with _Pool(results):
            return fn(*args, **kwargs)

    return run


def expm_phi(A, s):
    """``(e^{A s}, ∫_0^s e^{A τ} dτ)`` from one ``expm([[A, I], [0, 0]] s)`` (top-right block).

    ``s`` may be a traced scalar (a delay fraction), so this stays inside the graph and can be
    batched and differentiated.
    """
    n = A.shape[0]
    M = jnp.zeros((2 * n, 2 * n), A.dtype)
    M = M.at[:n, :n].set(A).at[:n, n:].set(jnp.eye(n, dtype=A.dtype))
    pool = _active_pool()
    E = expm(M * s) if pool is None else pool.request((M * s)[None])[0]
    return E[:n, :n], E[:n, n:]


def expm_phis(A, ss):
    """:func:`expm_phi` of one ``A`` at several horizons ``ss`` (a sequence of scalars) as one
    batched :func:`expm`: the same numbers bit for bit, one exponential's program compiled
    instead of ``len(ss)``. Returns a tuple of ``(e^{A s}, ∫_0^s e^{A τ} dτ)`` pairs."""
    n = A.shape[0]
    M = jnp.zeros((2 * n, 2 * n), A.dtype)
    M = M.at[:n, :n].set(A).at[:n, n:].set(jnp.eye(n, dtype=A.dtype))
    s = jnp.stack([jnp.asarray(v, A.dtype) for v in ss])
    pool = _active_pool()
    if pool is None:
        E = jax.vmap(lambda v: expm(M * v))(s)
    else:
        E = pool.request(M[None] * s[:, None, None])
    return tuple((E[i, :n, :n], E[i, :n, n:]) for i in range(len(ss)))


def expm_foh(M, s):
    """``(e^{M s}, Ψ0, Ψ1)`` with ``Ψ0 = ∫_0^s e^{M(s-σ)} dσ`` and ``Ψ1 = ∫_0^s e^{M(s-σ)} σ/s dσ``.

    These advance ``z' = M z + w(σ)`` over one step exactly when ``w`` is linear in σ
    (first-order hold): ``z(s) = e^{Ms} z(0) + Ψ0 w(0) + Ψ1 (w(s) - w(0))``.
    """
    q = M.shape[0]
    eye = jnp.eye(q, dtype=M.dtype)
    big = jnp.zeros((3 * q, 3 * q), M.dtype)
    big = big.at[:q, :q].set(M * s).at[:q, q:2 * q].set(eye * s).at[q:2 * q, 2 * q:].set(eye)
    pool = _active_pool()
    E = expm(big) if pool is None else pool.request(big[None])[0]
    return E[:q, :q], E[:q, q:2 * q], E[:q, 2 * q:]


def pinv_left(B):
    """Left inverse ``(BᵀB)⁻¹Bᵀ`` (the seed's ``(AᵀA)⁻¹Aᵀ`` is a typo for this)."""
    return jnp.linalg.solve(B.T @ B, B.T)
