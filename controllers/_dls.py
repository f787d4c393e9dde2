"""Damped least squares near singularities: ``J⁺ = Jᵀ (J Jᵀ + λ² 1)⁻¹`` for batched 6×6 Jacobians (Warp).

``λ² = (1 − (σ_min/threshold)²) lam²`` below ``threshold`` and 0 above it (Nakamura–Hanafusa / Maciejewski),
so it is the exact inverse away from singularities. ``σ_min²`` is the smallest eigenvalue of ``J Jᵀ`` by
cyclic Jacobi sweeps (converged to the working precision), the inverse by a 6×6 Cholesky factorization.

One Warp function (:func:`_dls_funcs`), used by :func:`damped_pinv` (one thread per world, a launch without
host synchronization: capturable in a CUDA graph) and by the fused compliance-step kernel.
"""

from functools import cache
from types import SimpleNamespace

import torch

from cfw_learn import warp_module

__all__ = ["damped_pinv"]

_DTYPES = {torch.float32: "float32", torch.float64: "float64"}
_MAX_SWEEPS = 30


@cache
def _dls_funcs(precision: str) -> SimpleNamespace:
    """``min_eig_sym6(A) -> σ²_min`` and ``dls_inverse(J, threshold, lam) -> J⁺`` (mat66) at a precision."""
    wp = warp_module()
    scalar = wp.float32 if precision == "float32" else wp.float64
    mat66 = wp.types.matrix(shape=(6, 6), dtype=scalar)
    eps2 = scalar(1e-14 if precision == "float32" else 1e-32)  # squared relative off-diagonal tolerance
    one, zero = scalar(1.0), scalar(0.0)

    @wp.func
    def min_eig_sym6(A: mat66):
        a = A
        frob = zero
        for i in range(6):
            for j in range(6):
                frob += a[i, j] * a[i, j]
        off = frob
        sweep = wp.int32(0)
        while sweep < _MAX_SWEEPS and off > eps2 * frob:
            for p in range(5):
                for q in range(p + 1, 6):
                    apq = a[p, q]
                    if apq != zero:
                        tau = (a[q, q] - a[p, p]) / (scalar(2.0) * apq)
                        t = one / (wp.abs(tau) + wp.sqrt(one + tau * tau))
                        if tau < zero:
                            t = -t
                        c = one / wp.sqrt(one + t * t)
                        s = t * c
                        for k in range(6):
                            if k != p and k != q:
                                akp = a[k, p]
                                akq = a[k, q]
                                a[k, p] = c * akp - s * akq
                                a[p, k] = a[k, p]
                                a[k, q] = s * akp + c * akq
                                a[q, k] = a[k, q]
                        a[p, p] = a[p, p] - t * apq
                        a[q, q] = a[q, q] + t * apq
                        a[p, q] = zero
                        a[q, p] = zero
            off = zero
            for i in range(6):
                for j in range(6):
                    if i != j:
                        off += a[i, j] * a[i, j]
            sweep += 1
        m = a[0, 0]
        for i in range(1, 6):
            m = wp.min(m, a[i, i])
        return wp.max(m, zero)

    @wp.func
    def dls_inverse(J: mat66, threshold: scalar, lam: scalar):
        M = J * wp.transpose(J)
        s2 = min_eig_sym6(M)
        th2 = threshold * threshold
        lam2 = zero
        if s2 < th2:
            lam2 = (one - s2 / th2) * lam * lam
        for i in range(6):
            M[i, i] = M[i, i] + lam2
        # M = L Lᵀ, then M⁻¹ column by column
        L = mat66()
        for j in range(6):
            s = M[j, j]
            for k in range(j):
                s -= L[j, k] * L[j, k]
            d = wp.sqrt(s)
            L[j, j] = d
            for i in range(j + 1, 6):
                s1 = M[i, j]
                for k in range(j):
                    s1 -= L[i, k] * L[j, k]
                L[i, j] = s1 / d
        Minv = mat66()
        for c in range(6):
            y = wp.vector(dtype=scalar, length=6)
            for i in range(6):
                v = zero
                if i == c:
                    v = one
                for k in range(i):
                    v -= L[i, k] * y[k]
                y[i] = v / L[i, i]
            for ii in range(6):
                i = 5 - ii
                v = y[i]
                for k in range(i + 1, 6):
                    v -= L[k, i] * y[k]
                y[i] = v / L[i, i]
            for i in range(6):
                Minv[i, c] = y[i]
        return wp.transpose(J) * Minv

    return SimpleNamespace(scalar=scalar, mat66=mat66, min_eig_sym6=min_eig_sym6, dls_inverse=dls_inverse)


@cache
def _dls_kernel(precision: str):
    wp = warp_module()
    f = _dls_funcs(precision)
    scalar, mat66, dls_inverse = f.scalar, f.mat66, f.dls_inverse

    def damped_pinv_kernel(
        # Model:
        threshold: scalar,
        lam: scalar,
        # Data in:
        J_in: wp.array(dtype=mat66),
        # Data out:
        P_out: wp.array(dtype=mat66),
    ):
        w = wp.tid()
        P_out[w] = dls_inverse(J_in[w], threshold, lam)

    damped_pinv_kernel.__name__ = f"damped_pinv_{precision}"
    damped_pinv_kernel.__qualname__ = damped_pinv_kernel.__name__
    return wp.kernel(damped_pinv_kernel, module="unique", enable_backward=False)


def damped_pinv(J: torch.Tensor, threshold: float, lam: float) -> torch.Tensor:
    """Damped least-squares inverse ``Jᵀ (J Jᵀ + λ² 1)⁻¹`` ``(B, 6, 6)`` of Jacobians ``J (B, 6, 6)``.

    ``λ² = (1 − (σ_min/threshold)²) lam²`` below ``threshold`` and 0 above it, so it is the exact inverse away
    from singularities and ``‖J⁺‖ <= 1/(2 lam)`` at them. One Warp launch, no host synchronization.

    Raises:
        ValueError: ``J`` is not a float32/float64 ``(B, 6, 6)`` tensor, or the parameters are not > 0.
    """
    if not isinstance(J, torch.Tensor) or J.dtype not in _DTYPES or J.ndim != 3 or J.shape[1:] != (6, 6):
        raise ValueError(f"J must be a float32/float64 tensor of shape (B, 6, 6), got {getattr(J, 'shape', J)!r}")
    if not (threshold > 0 and lam > 0):
        raise ValueError(f"threshold and lam must be > 0, got {threshold!r}, {lam!r}")
    wp = warp_module()
    prec = _DTYPES[J.dtype]
    mat66 = _dls_funcs(prec).mat66
    J = J.detach().contiguous()
    P = torch.empty_like(J)
    if J.shape[0]:
        dev = wp.device_from_torch(J.device)
        wp.launch(
            _dls_kernel(prec),
            dim=J.shape[0],
            inputs=[threshold, lam, wp.from_torch(J, dtype=mat66, return_ctype=True)],
            outputs=[wp.from_torch(P, dtype=mat66, return_ctype=True)],
            device=dev,
        )
    return P
