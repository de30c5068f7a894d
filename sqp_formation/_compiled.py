"""Every use of another package's private API, in one place, each with a public fallback.

Both are hot-path shortcuts into compiled code that the public API reaches only through
per-call checks and copies; both are feature-detected at import or setup, and the public
path is used when they are missing (``tests/test_compiled.py`` runs both).

``csc_matvec``, ``csr_matvec`` (out += A z for a CSC / CSR matrix given by its arrays)
    Private: ``scipy.sparse._sparsetools.csc_matvec`` / ``csr_matvec``, the kernels behind
    ``A @ z``. Public fallback: ``scipy.sparse.csc_array((data, indices, indptr)) @ z``
    added to ``out`` (the same kernel into a fresh vector, then one addition, so a sum
    into a nonzero ``out`` may differ in the last bit). Measured on the QP of the
    obstacle scenario at N = 20 (m = 483, n = 243, nnz(A) = 1163, nnz(P) = 514; best of
    5 x 5000 calls, a shared 2-core machine): A z 4.0 us against 31.7 us, P z 1.4 us
    against 34.7 us; the QP makes several products per SQP iteration.

``osqp_extension(solver)``
    Private: ``osqp.OSQP()._solver``, the compiled solver object that ``OSQP.update``,
    ``warm_start``, ``solve`` and ``update_settings`` call (osqp-python 1.x). The
    back-end calls it directly: ``update_data_vec``, ``update_data_mat``, ``warm_start``,
    ``solve``, ``solution``, ``info``, ``update_settings``. Public fallback: those
    ``OSQP`` methods (each copies its arrays and ``solve`` builds a result object; the
    values sent and returned are the same). Measured on the same QP, 400 alternating
    warm ``OSQPBackend.solve`` calls (values sent with P, warm start, 75 ADMM iterations):
    median 814 us against 858 us; sending the values and the warm start alone, 256 us
    against 313 us.

Checked against scipy 1.17.1 and osqp 1.1.3 (the versions installed here); pyproject
allows scipy >= 1.11 and osqp >= 1.0, < 2, whose private names are expected to match but
were not run here. A missing or changed name selects the public path; nothing else breaks.
"""

import scipy.sparse as sp


def public_csc_matvec(m, n, indptr, indices, data, z, out) -> None:
    """out += A z, A the (m, n) CSC matrix (indptr, indices, data), by the public API.

    Parameters
    ----------
    m, n : A's shape
    indptr, indices, data : A's CSC arrays
    z : (n,) vector
    out : (m,) vector, added to in place
    """
    out += sp.csc_array((data, indices, indptr), shape=(m, n)) @ z


def public_csr_matvec(m, n, indptr, indices, data, z, out) -> None:
    """out += A z, A the (m, n) CSR matrix (indptr, indices, data), by the public API.

    Parameters
    ----------
    m, n : A's shape
    indptr, indices, data : A's CSR arrays
    z : (n,) vector
    out : (m,) vector, added to in place
    """
    out += sp.csr_array((data, indices, indptr), shape=(m, n)) @ z


try:
    from scipy.sparse._sparsetools import csc_matvec, csr_matvec

    HAVE_SPARSETOOLS = True
except ImportError:  # the private module moved: the public products
    csc_matvec, csr_matvec = public_csc_matvec, public_csr_matvec
    HAVE_SPARSETOOLS = False

_OSQP_CALLS = (
    "update_data_vec",
    "update_data_mat",
    "warm_start",
    "solve",
    "solution",
    "info",
    "update_settings",
)


def osqp_extension(solver):
    """The compiled solver behind an ``osqp.OSQP`` after ``setup``, or None.

    Parameters
    ----------
    solver : an ``osqp.OSQP`` whose ``setup`` has run

    Returns
    -------
    Its ``_solver`` when it has every call the back-end makes (``update_data_vec``,
    ``update_data_mat``, ``warm_start``, ``solve``, ``solution``, ``info``,
    ``update_settings``); None otherwise (use the public ``OSQP`` methods).
    """
    ext = getattr(solver, "_solver", None)
    if ext is None or not all(hasattr(ext, name) for name in _OSQP_CALLS):
        return None
    return ext


__all__ = [
    "HAVE_SPARSETOOLS",
    "csc_matvec",
    "csr_matvec",
    "osqp_extension",
    "public_csc_matvec",
    "public_csr_matvec",
]
