"""Symbolic derivation of the pendulum kinematics (build time only, needs sympy).

The Lagrangian of a chain of rigid bodies, each hanging rigidly from its own
massless fibre (no rocking of a body relative to its fibre, as in the seed
paper), is

    L = sum_k [ 1/2 m_k |v_k|^2 + 1/2 w_k . (I_k w_k) - m_k g z_k ] - V_fibres

with v_k = J_k(q) q', w_k = W_k(q) q'.  Its mass matrix is therefore
``M(q) = sum_k m_k J_k^T J_k + W_k^T R_k I_k R_k^T W_k`` and the gravity
potential ``sum_k m_k g z_k(q)``.  This module derives, with sympy, the
position, Jacobians and the Hessian of the height of every body in the
coordinates of Tu et al. (2004) used by the seed paper (fibre direction by
Rx(theta) Ry(eta), torsion Rz(phi), elongation delta), and writes them as plain
numpy code into ``_kinematics.py``.  The runtime never imports sympy.

Run ``python -m peterfmu.derive`` to regenerate; a test checks that the
committed file is what this derivation produces.
"""
from __future__ import annotations

import re
from pathlib import Path

import sympy as sp

GENERATED = Path(__file__).with_name("_kinematics.py")
GENERATED_C = Path(__file__).parent / "native" / "peterfmu_kinematics.c"


def _rx(a):
    return sp.Matrix([[1, 0, 0], [0, sp.cos(a), -sp.sin(a)], [0, sp.sin(a), sp.cos(a)]])


def _ry(a):
    return sp.Matrix([[sp.cos(a), 0, sp.sin(a)], [0, 1, 0], [-sp.sin(a), 0, sp.cos(a)]])


def _rz(a):
    return sp.Matrix([[sp.cos(a), -sp.sin(a), 0], [sp.sin(a), sp.cos(a), 0], [0, 0, 1]])


def rot(a, b, c):
    """Rotation Rx(a) Ry(b) Rz(c): the paper's order for coordinates and misalignments."""
    return _rx(a) * _ry(b) * _rz(c)


def _vee(s):
    return sp.Matrix([s[2, 1], s[0, 2], s[1, 0]])


def angular_jacobian(r, q):
    """W(q) with w = W q' for a rotation matrix r(q): skew(w) = r' r^T."""
    return sp.Matrix.hstack(*[_vee(sp.simplify(r.diff(qi) * r.T)) for qi in q])


E3 = sp.Matrix([0, 0, 1])


def single_model():
    """Kinematics of the 1-soft-DoF pendulum (crossbar fastened, P1 fixed at the origin).

    The fibre hangs from P1 along -R e3 with R = Rx(theta) Ry(eta) Rz(phi); P2 is
    l0 + delta below P1 along the fibre.  The TM's principal frame is R R0 with
    R0 = Rx(theta0) Ry(eta0) Rz(phi0), the misalignment; its centre of mass sits
    l1 below P2 along the principal axis u3, the cube centre l_c - l0 below P2
    on the same axis.
    """
    q = sp.symbols("theta eta phi delta")
    l0, l1, l_c, th0, et0, ph0 = sp.symbols("l0 l1 l_c theta0 eta0 phi0")
    r = rot(q[0], q[1], q[2])
    body = r * rot(th0, et0, ph0)
    p2 = -(l0 + q[3]) * r * E3
    cm = p2 + body * (-l1 * E3)
    cube = p2 + body * (-(l_c - l0) * E3)
    geometry = (l0, l1, l_c, th0, et0, ph0)
    bodies = {"tm": (cm, body, angular_jacobian(r, q))}
    return q, geometry, bodies, cube


def double_model():
    """Kinematics of PETER with the crossbar released (2 soft DoF).

    Body a (crossbar + counterweights) hangs from the upper fibre (origin P0,
    length La + delta_a, orientation Ra = Rx(theta_a) Ry(eta_a) Rz(phi_a), principal
    frame Ra R0a).  Its centre of mass sits at (0, a_cm_y, -l1a) from the upper
    fibre's lower clamp Pa in its own frame; the lower fibre is clamped at
    P1 = Pa + Ra R0a (0, d, -h), i.e. d off the upper fibre's axis along the y arm.
    Body b (the TM) hangs from P1 exactly as in :func:`single_model`, with the
    absolute angles theta_b, eta_b, phi_b.
    """
    q = sp.symbols("theta_a eta_a phi_a delta_a theta_b eta_b phi_b delta_b")
    La, l1a, a_cm_y, d, h, th0a, et0a, ph0a = sp.symbols(
        "a_l0 a_l1 a_cm_y a_arm a_drop a_theta0 a_eta0 a_phi0")
    l0, l1, l_c, th0, et0, ph0 = sp.symbols("l0 l1 l_c theta0 eta0 phi0")
    ra = rot(q[0], q[1], q[2])
    body_a = ra * rot(th0a, et0a, ph0a)
    pa = -(La + q[3]) * ra * E3
    cm_a = pa + body_a * sp.Matrix([0, a_cm_y, -l1a])
    p1 = pa + body_a * sp.Matrix([0, d, -h])
    rb = rot(q[4], q[5], q[6])
    body_b = rb * rot(th0, et0, ph0)
    p2 = p1 - (l0 + q[7]) * rb * E3
    cm_b = p2 + body_b * (-l1 * E3)
    cube = p2 + body_b * (-(l_c - l0) * E3)
    geometry = (La, l1a, a_cm_y, d, h, th0a, et0a, ph0a, l0, l1, l_c, th0, et0, ph0)
    bodies = {"crossbar": (cm_a, body_a, angular_jacobian(ra, q)),
              "tm": (cm_b, body_b, angular_jacobian(rb, q))}
    return q, geometry, bodies, cube


def _cse(args_q, args_p, expr):
    """``expr`` in the array arguments q[i], p[i], as common subexpressions and the reduced matrix."""
    qs = sp.MatrixSymbol("q", len(args_q), 1)
    ps = sp.MatrixSymbol("p", len(args_p), 1)
    sub = {s: qs[i, 0] for i, s in enumerate(args_q)}
    sub.update({s: ps[i, 0] for i, s in enumerate(args_p)})
    reps, (reduced,) = sp.cse(sp.Matrix(expr).xreplace(sub), symbols=sp.numbered_symbols("t"))
    return reps, reduced


def _function(name, args_q, args_p, expr, doc):
    """numpy source of one function returning ``expr`` (a sympy Matrix)."""
    reps, reduced = _cse(args_q, args_p, expr)
    printer = sp.printing.numpy.NumPyPrinter({"fully_qualified_modules": False})
    body = [f"def {name}(q, p):", f'    """{doc}"""']
    for sym, val in reps:
        body.append(f"    {sym} = {printer.doprint(val)}")
    rows = ", ".join(
        "[" + ", ".join(printer.doprint(reduced[i, j]) for j in range(reduced.shape[1])) + "]"
        for i in range(reduced.shape[0]))
    body.append(f"    return array([{rows}], dtype=float)")
    return re.sub(r"\b([qp])\[(\d+), 0\]", r"\1[\2]", "\n".join(body))


def _c_function(name, args_q, args_p, expr, doc):
    """C source of ``void name(const double *q, const double *p, double *out)``, out row-major."""
    reps, reduced = _cse(args_q, args_p, expr)
    lines = [f"/* {doc} */", f"void {name}(const double *q, const double *p, double *out)", "{"]
    for sym, val in reps:
        lines.append(f"    const double {sym} = {sp.ccode(val)};")
    for i in range(reduced.shape[0]):
        for j in range(reduced.shape[1]):
            lines.append(f"    out[{i * reduced.shape[1] + j}] = {sp.ccode(reduced[i, j])};")
    lines.append("}")
    return re.sub(r"\b([qp])\[(\d+), 0\]", r"\1[\2]", "\n".join(lines))


def _model_functions(tag, model, function=None):
    _function_ = function or _function
    q, geometry, bodies, cube = model()
    qv = sp.Matrix(q)
    out = [] if function else [f"{tag.upper()}_COORDINATES = {tuple(str(s) for s in q)!r}",
                               f"{tag.upper()}_GEOMETRY = {tuple(str(s) for s in geometry)!r}",
                               f"{tag.upper()}_BODIES = {tuple(bodies)!r}"]
    for bname, (cm, frame, w) in bodies.items():
        z = cm[2]
        pre = f"{tag}_{bname}"
        out.append(_function_(f"{pre}_position", q, geometry, cm, "Centre of mass [m], shape (3, 1)."))
        out.append(_function_(f"{pre}_jacobian", q, geometry, cm.jacobian(qv),
                             "d(centre of mass)/dq, shape (3, n)."))
        out.append(_function_(f"{pre}_height_hessian", q, geometry, sp.hessian(z, q),
                             "d2 z_cm / dq2 [m per unit^2], shape (n, n)."))
        out.append(_function_(f"{pre}_frame", q, geometry, frame,
                             "Principal frame of the body (columns u1, u2, u3), shape (3, 3)."))
        out.append(_function_(f"{pre}_angular_jacobian", q, geometry, w,
                             "W(q) with angular velocity w = W q' [rad/s], shape (3, n)."))
    out.append(_function_(f"{tag}_cube_position", q, geometry, cube, "TM cube centre [m], shape (3, 1)."))
    out.append(_function_(f"{tag}_cube_jacobian", q, geometry, cube.jacobian(qv),
                         "d(cube centre)/dq, shape (3, n)."))
    return out


def generate() -> str:
    """Source text of ``_kinematics.py``."""
    head = ('"""GENERATED by peterfmu.derive from the symbolic kinematics. Do not edit.\n\n'
            'q: generalized coordinates, p: geometry parameters (see *_GEOMETRY)."""\n'
            "from numpy import array, sin, cos  # noqa: F401\n")
    parts = []
    for tag, model in (("single", single_model), ("double", double_model)):
        parts.extend(_model_functions(tag, model))
    return head + "\n\n" + "\n\n\n".join(parts) + "\n"


def generate_c() -> str:
    """Source text of ``native/peterfmu_kinematics.c``: the same functions as ``_kinematics.py``."""
    parts = ["/* GENERATED by peterfmu.derive from the symbolic kinematics. Do not edit.",
             " * q: generalized coordinates, p: geometry parameters, out: row-major result. */",
             "#include <math.h>", "#include \"peterfmu_kinematics.h\"", ""]
    for tag, model in (("single", single_model), ("double", double_model)):
        parts.extend(_model_functions(tag, model, function=_c_function))
    return "\n\n".join(parts) + "\n"


def main():
    GENERATED.write_text(generate())
    print(f"wrote {GENERATED}")
    GENERATED_C.parent.mkdir(exist_ok=True)
    GENERATED_C.write_text(generate_c())
    print(f"wrote {GENERATED_C}")


if __name__ == "__main__":
    main()
