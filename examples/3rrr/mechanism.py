"""Planar 3-RRR parallel manipulator: a user's own mechanism for pmcalib.

Three legs hold a triangular platform.  Leg i is revolute-revolute-revolute:

* an actuated crank of length a_i turns about the base pivot A_i by the motor angle
  theta_i, whose zero is offset by theta_i_offset, and reaches the elbow C_i;
* a passive distal link of length b_i joins the elbow C_i (a passive revolute) to the
  platform pivot B_i (a passive revolute), which is given in the platform frame.

The pose is the platform frame's origin P = (x, y) and its orientation phi, all three
measured.  Closing each leg's loop A_i -> C_i -> B_i gives one equation per distal link.
The inverse kinematics is closed form (each leg is a two-link arm reaching B_i, with an
elbow sign per leg); the forward kinematics has no closed form (up to six assembly
modes) and is solved numerically by pmcalib from the robot's reference pose.

    pmcalib derive mechanism.py --out generated     # code, proofs, document, figure
"""

from pmcalib.derive import (
    ClosedForm,
    Constraint,
    Drawing,
    Loop,
    Mechanism,
    norm2,
    quantity,
    rotate,
    sign,
    two_link_angle,
    unit,
)
from sympy import Matrix

LEGS = (1, 2, 3)

# --- Parameters --------------------------------------------------------------
# Reference values (the generator's random checks draw around them, ± spread): base
# pivots on a circle of radius 120 mm, platform pivots on one of 30 mm, at 210°, 330°
# and 90°; cranks and distal links 60 mm.
_A = {1: (-103.92, -60.0), 2: (103.92, -60.0), 3: (0.0, 120.0)}
_B = {1: (-25.98, -15.0), 2: (25.98, -15.0), 3: (0.0, 30.0)}
A, B, a, b, offset = {}, {}, {}, {}, {}
for i in LEGS:
    A[i] = Matrix([quantity(f"A{i}{ax}", "mm", f"base pivot of leg {i}, {ax}", f"A_{{{i}{ax}}}",
                            reference=_A[i][k], spread=4.0) for k, ax in enumerate("xy")])
for i in LEGS:
    B[i] = Matrix([quantity(f"B{i}{ax}", "mm", f"platform pivot of leg {i}, {ax} (platform "
                            "frame)", f"B_{{{i}{ax}}}", reference=_B[i][k], spread=4.0)
                   for k, ax in enumerate("xy")])
for i in LEGS:
    a[i] = quantity(f"a{i}", "mm", f"crank A{i}–C{i} of leg {i}", f"a_{i}",
                    reference=60.0, spread=4.0, positive=True)
for i in LEGS:
    b[i] = quantity(f"b{i}", "mm", f"distal link C{i}–B{i} of leg {i}", f"b_{i}",
                    reference=60.0, spread=4.0, positive=True)
for i in LEGS:
    offset[i] = quantity(f"theta{i}_offset", "rad", f"zero offset of the motor of leg {i}",
                         rf"\theta_{{{i},0}}", reference=0.0, spread=0.1)

# --- Joints q and pose (x, y, phi) -------------------------------------------
# zero=: where the reading or coordinate is zero, as a user finds it on the machine
# (`pmcalib mechanisms` and `pmcalib init` print it)
theta = {i: quantity(f"theta{i}", "rad", f"motor angle of leg {i}", rf"\theta_{i}",
                     sample_range=(-3.14, 3.14),
                     zero=f"0 with crank {i} at the angle θ{i},0 from the x axis; grows "
                          "counter-clockwise") for i in LEGS}
x = quantity("x", "mm", "platform frame origin P, x", "x", sample_range=(-30.0, 30.0),
             zero="the origin of the base frame, the frame the platform is measured in")
y = quantity("y", "mm", "platform frame origin P, y", "y", sample_range=(-30.0, 30.0),
             zero="the origin of the base frame; y is x turned a quarter turn "
                  "counter-clockwise")
phi = quantity("phi", "rad", "platform orientation", r"\varphi", sample_range=(-0.4, 0.4),
               zero="0 with the platform frame's axes parallel to the base frame's")

elbow = {i: sign(f"s{i}", f"working mode of leg {i}: elbow C{i} on the left (+1) or right "
                 f"(-1) of A{i}→B{i}", f"s_{i}") for i in LEGS}

P = Matrix([x, y])

# --- The vector loop ---------------------------------------------------------
loop = Loop()
# platform pivot i in the base frame: P plus B_i turned by φ
Bw = {i: loop.point(f"B{i}w", P + rotate(phi, B[i]),
                    f"platform pivot {i} in the base frame: P + R(φ)·B{i}",
                    f"{{}}^{{0}}B_{{{i}}}")
      for i in LEGS}
# (the inverse kinematics starts from here: the platform pivots depend on the pose only)
ik = Loop(reuse=loop)
# elbow of leg i: the crank a_i turned to θ_i + θ_i,0 about A_i
C = {i: loop.point(f"C{i}", A[i] + a[i] * unit(theta[i] + offset[i]),
                   f"elbow of leg {i}: the crank a{i} turned to θ{i} + θ{i},0 about A{i}")
     for i in LEGS}

# --- Loop closure: each distal link keeps its length -------------------------
# f_i: the platform pivot B_i is b_i away from the elbow C_i
f = {i: norm2(Bw[i] - C[i]) - b[i]**2 for i in LEGS}

# --- Inverse kinematics: each leg is a two-link arm reaching its platform pivot ---
# the crank's direction from the law of cosines in the triangle A_i, C_i, B_i, less the
# motor's zero offset
theta_ik = {i: two_link_angle(ik, A[i], Bw[i], a[i], b[i], elbow[i], distance=f"r{i}",
                              latex=f"r_{i}") - offset[i]
            for i in LEGS}

MECHANISM = Mechanism(
    name="rrr3",
    title="Planar 3-RRR parallel manipulator",
    summary=(
        "Three revolute–revolute–revolute legs hold a triangular platform. Leg i turns an "
        "actuated crank of length a_i about its base pivot A_i by the motor angle θ_i, whose "
        "zero is offset by θ_i,0, reaching the elbow C_i; a passive distal link of length "
        "b_i joins C_i to the platform pivot B_i, given in the platform frame. The pose is "
        "the platform frame's origin P = (x, y) and orientation φ, all three measured. The "
        "inverse kinematics is closed form, one elbow sign per leg; the forward kinematics "
        "has no closed form and is solved numerically from a reference pose. Calibration "
        "refines the 21 geometric parameters."
    ),
    params=(*A[1], *A[2], *A[3], *B[1], *B[2], *B[3], a[1], a[2], a[3], b[1], b[2], b[3],
            offset[1], offset[2], offset[3]),
    joints=(theta[1], theta[2], theta[3]),
    pose=(x, y, phi),
    intermediates=loop.steps,
    constraints=tuple(
        Constraint(f"f{i}", f[i], f"the distal link C{i}–B{i} has length b{i}", f"f_{i}")
        for i in LEGS
    ),
    inverse_kinematics=ClosedForm(
        steps=ik.steps,
        outputs={theta[i]: theta_ik[i] for i in LEGS},
        modes=(elbow[1], elbow[2], elbow[3]),
        wrap=(theta[1], theta[2], theta[3]),
        explanation=(
            "Each leg is a two-link arm (crank a_i, distal link b_i) from A_i that must reach "
            "its platform pivot B_i, placed by the pose. In the triangle A_i, C_i, B_i the "
            "sides are a_i, b_i and r_i = |B_i − A_i|, so the law of cosines gives the angle "
            "at A_i between A_i→B_i and the crank; s_i picks the elbow side. Removing the "
            "zero offset θ_i,0 gives the motor angle, wrapped to (−π, π]. An arccos argument "
            "outside [−1, 1] means B_i is out of the leg's reach: the row is NaN."
        ),
    ),
    drawing=Drawing(
        points={
            **{f"A{i}": (A[i][0], A[i][1]) for i in LEGS},
            **{f"C{i}": (C[i][0], C[i][1]) for i in LEGS},
            **{f"B{i}": (Bw[i][0], Bw[i][1]) for i in LEGS},
            "P": (P[0], P[1]),
        },
        links=(("A1", "A2", "ground"), ("A2", "A3", "ground"), ("A3", "A1", "ground"),
               *((f"A{i}", f"C{i}", "link") for i in LEGS),
               *((f"C{i}", f"B{i}", "link") for i in LEGS),
               ("B1", "B2", "link"), ("B2", "B3", "link"), ("B3", "B1", "link")),
    ),
)
