"""Named tolerances and limits, one place for each (the lowest layer: imports nothing).

Several of these are baked into the generated C of :mod:`constrained_servo.compiled`; its
cache key hashes every source file of the package, so changing one here rebuilds it.
"""

#: Depth [m] at or below which a point counts as behind a camera.
MIN_DEPTH = 1e-9
#: A feature beyond this many pixels [px] is tracker garbage, not a measurement: every law
#: (numpy and compiled) treats its point as lost.
ABSURD_PX = 1e6
#: Hadamard ratio det(A) / prod(diag(A)) below which a normal matrix counts as singular.
#: It is 1 for orthogonal columns and 0 for dependent ones, whatever the column units
#: (px/m against px/rad); four points give ~1e-3 (monocular) to ~0.2 (stereo).
SINGULAR_RATIO = 1e-10
#: Gradient norm (F of unit Frobenius norm, pixel units) below which a point's constraint
#: is called degenerate.
DEGENERATE_GRADIENT_TOL = 1e-12
#: Squared regularisation of J_tool J_tool^T in the QP's self-motion projector (numpy
#: builder and generated C alike).
SELF_MOTION_EPS2 = 1e-12
#: Eigenvalues of the normalised primary Hessian below this (times the largest) span its null space.
NULL_SPACE_TOL = 1e-8
#: The tasks act in the null space when tr(Z^T T Z) exceeds this times tr(T); below it the
#: second stage's cost is rounding noise, which its damping would amplify into a z.
NULL_SPACE_ACTION_TOL = 1e-8
#: Stage-2 rows with less slack than this [rad/s] are active at z = 0.
PINNED_TOL = 1e-9
#: A solution may violate a constraint by this much [rad/s, px] before it counts as a failure.
FEASIBILITY_TOL = 1e-5
#: A joint within this of its position bound [rad/s] is reported at the bound.
ACTIVE_TOL = 1e-6
#: QP data above this magnitude is absurd and never reaches a solver: the builder normalises
#: the cost to unit mean stiffness, bounds are in rad/s, visibility rows in px.
DATA_SCALE_LIMIT = 1e10
#: Default time budget of one QP cycle, as a fraction of the control period [-].
TIME_BUDGET_FRACTION = 0.8
#: Stand-in for an infinite bound, understood by every backend.
INFINITY = 1e30
