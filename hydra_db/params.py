"""HSM parameters: the paper's Table 1 defaults, validated, to and from plain dicts.

Every field is checked by :meth:`HSMParams.validate` before any work starts, and the error names the
parameter and its allowed range.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, fields
from typing import Any

from .errors import HydraInputError

METHODS = ("fast", "paper")
# The length unit in which Table 1 is written: the mean contact distance (2 * mean radius) of the paper's 24
# disks, R1 + R2 = 0.13360268 + 0.09543049 (their xy_24ParticleData.mat). dist_ext = 0.16 is 0.70 of it.
TABLE1_LENGTH_UNIT = 0.22903317
TABLE1_DT = 1e-3  # Table 1's time step, in the time unit of the same system (epsilon = 1, TABLE1_LENGTH_UNIT)
# Table 1's parameters that are lengths (scaled by for_system) and the one that is a time (flow time scales as
# length^2 / energy for the gradient flow x' = -grad V).
LENGTH_PARAMS = ("dist_ext", "tol", "tol_min", "tol_sad", "tol_diff")
EXTENSIONS = ("random", "particle")
INTERPOLATIONS = ("linear", "spline")
FAST_INTEGRATORS = ("rkl", "rkl2", "euler")


@dataclass(frozen=True)
class HSMParams:
    """Parameters of the Hydra String Method.

    Defaults are Table 1 of Moakler & Newhall (nu, dt, tol_diff, n_step_max, dist_ext, n_images,
    n_strings, tol). ``tol_min`` and ``tol_sad`` default to ``tol``.
    """

    nu: float = field(default=2.0, metadata={"help": "climbing strength of the last image (the paper's Eq. 1); > 1"})
    dt: float = field(default=TABLE1_DT, metadata={"help": "time step of the string's flow (method paper; the fast "
                                                      "integrator's first step)"})
    tol_diff: float = field(default=1e-8, metadata={"help": "a string has stopped when no image moves more than this "
                                                            "per step"})
    n_step_max: int = field(default=100_000, metadata={"help": "steps at most per climbing string"})
    dist_ext: float = field(default=0.16, metadata={"help": "length of each string's initial extension from the "
                                                            "minimum (a length; see --system-units)"})
    n_images: int = field(default=10, metadata={"help": "images per string (>= 3)"})
    n_strings: int = field(default=24, metadata={"help": "climbing strings launched from each minimum"})
    tol: float = field(default=1e-2, metadata={"help": "distance under which two states are the same; also sets "
                                                       "tol_min and tol_sad unless they are given"})
    tol_min: float | None = field(default=None, metadata={"help": "distance under which two minima are the same "
                                                                  "(default: tol)"})
    tol_sad: float | None = field(default=None, metadata={"help": "distance under which two saddles are the same "
                                                                  "(default: tol)"})
    method: str = field(default="fast", metadata={"help": "paper: the algorithm as published; fast: stabilised "
                                                          "integrator and Newton refinement to the same saddle"})
    extend: str = field(default="particle", metadata={"help": "direction of the initial extension: one random "
                                                              "particle, or a random direction of all"})
    interp: str = field(default="linear", metadata={"help": "re-interpolation of the string by arclength"})
    # The authors' MATLAB code descends half the gradient (its dV is grad(V)/2); `paper` keeps that.
    paper_grad_scale: float = field(default=0.5, metadata={"help": "method paper: fraction of the gradient the "
                                                                   "flow descends (the authors' code: 0.5)"})
    # `fast` refines the saddle and the minima until max|grad V| over free DOF is at most this many force units
    # (the system's energy_scale / length_scale, hydra_db.engine.scales): relative, so it means the same at any
    # epsilon and length scale.
    refine_tol: float = field(default=1e-10, metadata={"help": "method fast: refine saddles and minima until "
                                                               "max|grad V| is at most this many force units (ε / "
                                                               "contact distance)"})
    # Number of images stored per half of each MEP (climb and descent); None means n_images.
    mep_images: int | None = field(default=None, metadata={"help": "images stored per half of each MEP (default: "
                                                                   "n_images)"})
    # A string whose energy exceeds E_min + energy_cap is a runaway. None: no cap beyond NaN/inf.
    energy_cap: float | None = field(default=None, metadata={"help": "a string more than this above its minimum's "
                                                                     "energy is a runaway (default: no cap)"})
    # --- The engine's knobs beyond Table 1. Each changes what a climb finds, so each lives here and is stored with
    # the run. Defaults were measured on paper24 (benchmarks/bench_engine.py) and are relative to the system's
    # scales (dist_ext, lambda_max, force units), so they mean the same for any epsilon and length.
    # Both methods: a string longer than this many dist_ext is a runaway.
    runaway_length: float = field(default=50.0, metadata={"help": "both methods: a string longer than this many "
                                                                  "dist_ext is a runaway"})
    # paper: a stopped string is a saddle only within this many dist_ext of the stationary point (Newton
    # estimate max|grad V| / softest |lambda|); Table 1's stopping rule leaves ~1e-4 on paper24.
    paper_stationary_rel: float = field(default=5e-3, metadata={
        "help": "paper: the stationarity check's distance bound, in dist_ext"})
    # fast: RKL2 integrator ("rkl2", second order), RKL1 ("rkl", first order: the default until the fifth
    # session) or explicit Euler at 1/lambda_max ("euler", kept for comparison). Which saddle a string reaches
    # hangs on when its cuts fire; RKL2 follows paper's path closely enough that fast reached paper's saddle on
    # 80 of 87 strings of the scene table against 74 with RKL1, at 1.2-1.3x RKL1's CPU (docs/engine.md).
    fast_integrator: str = field(default="rkl2", metadata={"help": "fast: climbing integrator, rkl2, rkl or euler"})
    # fast: no image moves more than move_cap * dist_ext / (n_images - 1) in one RKL step.
    move_cap: float = field(default=0.5, metadata={"help": "fast: largest image move per step, in image spacings"})
    # fast: largest RKL time step, in units of 1 / lambda_max (at most ~sqrt(1.25 * h_cap_stiff) stages a step).
    h_cap_stiff: float = field(default=261.0, metadata={"help": "fast: largest RKL step, in units of 1/lambda_max"})
    # fast: "the string has stopped" when no image moves more than tol_diff per stop_time_stiff / lambda_max of
    # flow time (the paper's effective step dt * paper_grad_scale is 0.13 / lambda_max on paper24).
    stop_time_stiff: float = field(default=0.13, metadata={
        "help": "fast: flow time, in 1/lambda_max, over which tol_diff judges a stopped string"})
    # fast: at most this many integrator steps per climb (or n_step_max if smaller): every converged fast climb
    # measured took <= 1633 steps; one still moving after 5000 creeps along flat or marginal directions.
    fast_max_steps: int = field(default=5000, metadata={"help": "fast: step budget of one climb"})
    # fast: first hand-off to the saddle refinement when the climbing image's max |grad V| <= handoff_rel *
    # lambda_max * dist_ext (1.04e-2 on paper24); each failed hand-off tightens it 10x, at most handoff_attempts
    # times.
    handoff_rel: float = field(default=2.5e-4, metadata={
        "help": "fast: first hand-off at max|grad V| <= handoff_rel * lambda_max * dist_ext"})
    handoff_attempts: int = field(default=4, metadata={"help": "fast: hand-offs tried, each 10x tighter"})
    # fast: the refined saddle must stay within handoff_radius * dist_ext of the climbing image. 0.1 agreed with
    # paper on one more paper24 string of 24 (22 vs 21) but linked 1 of 3 strings at N = 1024 against 2 of 3.
    # 0.5 (eighth session; 0.25 before): paper24 string 21 ends on paper's saddle (23 of 24), and every other
    # string of the 20 scenes, N = 1024 and 4096 included, ends exactly as with 0.25 (bench_scenes_fast)
    handoff_radius: float = field(default=0.5, metadata={
        "help": "fast: the refined saddle stays within this many dist_ext of the climbing image"})
    # fast: a string that creeps (still climbing creep_handoff_steps steps after its last hand-off, or its start,
    # or out of step budget, with no verdict yet) is refined from its climbing image, allowed creep_rescue_radius
    # dist_ext (0: never); a saddle verified there, linked or not (the bridge takes a not_linked one up), is the
    # climb's verdict, else the climb goes on. Creeping strings slide along a flat ridge towards a saddle beyond
    # handoff_radius (disks N = 1024, phi 0.95, string 1: three hand-offs walk out of 0.25 dist_ext; from the
    # third, 1.0 converges 0.96 dist_ext away), or jitter next to one with max |grad V| above the threshold
    # (N = 4096, phi 0.95, string 1: 4672 steps after its second hand-off, 0.04 dist_ext from the saddle, 160x
    # the threshold; 4 iterations from there converge). Measured (docs/engine.md): 1000 steps changes no outcome
    # of the 104 strings of the 13 scenes up to N = 512, and ends those two strings linked.
    creep_rescue_radius: float = field(default=1.0, metadata={
        "help": "fast: a creeping climb is refined from its climbing image within this many dist_ext (0: never)"})
    # fast: a climb whose hand-offs all failed to converge (the string stopped, ran out of attempts or of steps, or
    # creeps on past a failed creep rescue) is relaxed from the failed hand-off point with the lowest max |grad V|
    # (again only after another hand-off has failed): hybrid eigenvector-following, uphill
    # along the unstable mode and L-BFGS on the energy orthogonal to it (refine.relax_to_saddle), allowed this
    # many dist_ext (0: never). Near jamming at large N the saddle lies along extended soft modes the flow has not
    # relaxed: disks N = 4096, phi 0.86, the relaxation converged 0.2-3.4 dist_ext from the hand-off point (ninth
    # and tenth sessions); strings whose hand-offs verify a saddle never reach it.
    tangent_rescue_radius: float = field(default=4.0, metadata={
        "help": "fast: after hand-offs that all failed, relax to a saddle within this many dist_ext (0: never)"})
    creep_handoff_steps: int = field(default=1000, metadata={
        "help": "fast: refine from a string still climbing this many steps after its last hand-off (0: only when "
                "the step budget runs out)"})
    # fast: a hand-off point with more negative Hessian modes than this is not near an index-1 saddle.
    handoff_max_negative: int = field(default=3, metadata={
        "help": "fast: most negative Hessian modes at a hand-off point"})
    # fast: a hand-off point with too many negative modes sits on ridges the flow leaves only slowly (rate |lambda|
    # of soft unstable modes, common at large N): step it downhill off every negative mode but the one along the
    # string before the climb resumes (descent's step off a saddle). False: the climb just resumes.
    handoff_kick: bool = field(default=True, metadata={
        "help": "fast: step a hand-off point with too many negative modes off its extra ones"})
    # fast: a verified saddle whose descent towards the origin ends in another minimum m' (not_linked) lies beyond
    # a basin next to x_min's: the string crossed the low ridge between x_min and m' without an energy maximum on
    # its images. Climb once more from x_min, extended towards m', for the saddle on that ridge (linked to x_min).
    bridge_unlinked: bool = field(default=True, metadata={
        "help": "fast: after a not_linked saddle, climb once more from x_min towards the minimum its descent reached"})
    # fast: a rattler that only touches its neighbours (overlaps far below the packing's) is relaxed back to
    # touching at every refinement iterate, and the step is taken on the rest (refine.refine_saddle and
    # refine.refine_minimum, the Newton end of fast descents).
    refine_relax_rattlers: bool = field(default=True, metadata={
        "help": "fast: relax rattlers that only touch during saddle and minimum refinement, refining the rest"})
    # fast: P-RFO / min-mode iterations per hand-off, and its trust radius (start, largest) in dist_ext.
    refine_max_iter: int = field(default=30, metadata={"help": "fast: saddle refinement iterations per hand-off"})
    refine_stall_trust: float = field(default=1e-3, metadata={
        "help": "fast: a refinement stops once its trust radius is below this fraction of its first one, or below "
                "10x it while max |grad V| is twice its lowest (0: never; not applied where the contact curvature "
                "diverges, alpha < 2)"})
    refine_trust: float = field(default=0.05, metadata={"help": "fast: refinement's first trust radius, in dist_ext"})
    refine_max_trust: float = field(default=0.1, metadata={
        "help": "fast: refinement's largest trust radius, in dist_ext"})
    # fast descents: the flow hands over to Newton once max |grad V| <= min(descent_handoff_rel * lambda_max *
    # length_scale, descent_handoff_force_rel force units) (4.4e-3 on paper24).
    descent_handoff_rel: float = field(default=4.4e-5, metadata={
        "help": "fast descents: Newton hand-off at max|grad V| <= this * lambda_max * length_scale"})
    descent_handoff_force_rel: float = field(default=1e-3, metadata={
        "help": "fast descents: ... and at most this many force units"})
    # fast descents: largest RKL time step, in units of 1 / lambda_max. A descent needs less trajectory accuracy
    # than a climb (only the basin it ends in), so it may take longer steps: at N = 4096 (disks, phi 0.9) a
    # saddle's descent took 3308 steps and 30 s CPU at 261, 435 steps and 11 s at 2000, to the same minimum;
    # paper24, disks 64, Hertzian walls 19, spheres 64 and alpha 1.5 found the same linked saddles at 261 and
    # 2000 (2026-12-16). 8000 was faster still (6.3 s) but sent one paper24 link descent (seed 0) into another
    # basin. Surfaces with unbounded curvature (alpha < 2) keep the climb's h_cap_stiff: at alpha = 1.5, N = 32 the
    # long steps sent one link descent to another basin.
    descent_h_cap_stiff: float = field(default=2000.0, metadata={
        "help": "fast descents: largest RKL step, in units of 1/lambda_max"})
    extra: dict = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        if self.tol_min is None:
            object.__setattr__(self, "tol_min", self.tol)
        if self.tol_sad is None:
            object.__setattr__(self, "tol_sad", self.tol)
        if self.mep_images is None:
            object.__setattr__(self, "mep_images", self.n_images)
        self.validate()

    def validate(self) -> "HSMParams":
        def positive(name: str) -> None:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
                raise HydraInputError(f"{name} must be a finite number > 0, got {v!r}")

        def integer_at_least(name: str, low: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise HydraInputError(f"{name} must be an integer >= {low}, got {v!r}")

        def choice(name: str, allowed: tuple[str, ...]) -> None:
            v = getattr(self, name)
            if v not in allowed:
                raise HydraInputError(f"{name} must be one of {', '.join(allowed)}; got {v!r}")

        if not isinstance(self.nu, (int, float)) or not math.isfinite(self.nu) or self.nu <= 1:
            raise HydraInputError(f"nu must be a finite number > 1 (the climbing image must climb), got {self.nu!r}")
        for name in ("dt", "tol_diff", "dist_ext", "tol", "tol_min", "tol_sad", "paper_grad_scale", "refine_tol",
                     "runaway_length", "paper_stationary_rel", "move_cap", "h_cap_stiff", "stop_time_stiff",
                     "handoff_rel", "handoff_radius", "refine_trust", "refine_max_trust", "descent_handoff_rel",
                     "descent_handoff_force_rel", "descent_h_cap_stiff"):
            positive(name)
        integer_at_least("fast_max_steps", 1)
        integer_at_least("handoff_attempts", 0)
        integer_at_least("handoff_max_negative", 1)
        integer_at_least("refine_max_iter", 1)
        integer_at_least("creep_handoff_steps", 0)
        v = self.creep_rescue_radius
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise HydraInputError(f"creep_rescue_radius must be a finite number >= 0 (0: no rescue), got {v!r}")
        v = self.tangent_rescue_radius
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise HydraInputError(f"tangent_rescue_radius must be a finite number >= 0 (0: no rescue), got {v!r}")
        v = self.refine_stall_trust
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v < 1.0:
            raise HydraInputError(f"refine_stall_trust must be a number in [0, 1) (0: never stop), got {v!r}")
        choice("fast_integrator", FAST_INTEGRATORS)
        for name in ("handoff_kick", "bridge_unlinked", "refine_relax_rattlers"):
            if not isinstance(getattr(self, name), bool):
                raise HydraInputError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.refine_max_trust < self.refine_trust:
            raise HydraInputError(f"refine_max_trust must be >= refine_trust ({self.refine_trust!r}), "
                                  f"got {self.refine_max_trust!r}")
        integer_at_least("n_images", 3)
        integer_at_least("mep_images", 2)
        integer_at_least("n_strings", 1)
        integer_at_least("n_step_max", 1)
        choice("method", METHODS)
        choice("extend", EXTENSIONS)
        choice("interp", INTERPOLATIONS)
        if self.energy_cap is not None:
            positive("energy_cap")
        return self

    @classmethod
    def for_system(cls, potential, **overrides: Any) -> "HSMParams":
        """Table 1 read in the system's own units: its lengths (LENGTH_PARAMS) are multiplied by
        potential.length_scale / TABLE1_LENGTH_UNIT and dt by that ratio squared over potential.energy_scale,
        so a packing of smaller disks gets a proportionally shorter extension and tighter tolerances (on
        paper24 the result is Table 1 itself, to 1e-8). n_step_max is a count and stays: under a pure change of
        units dt * lambda_max is unchanged and so is the number of steps; larger packings have softer modes
        and may need more (pass n_step_max). ``overrides`` are applied afterwards, unscaled."""
        ratio = float(potential.length_scale) / TABLE1_LENGTH_UNIT
        energy = float(potential.energy_scale)
        base = cls()
        scaled = {name: getattr(base, name) * ratio for name in LENGTH_PARAMS}
        scaled["dt"] = base.dt * ratio * ratio / energy
        unknown = sorted(set(overrides) - {f.name for f in fields(cls)})
        if unknown:
            raise HydraInputError(f"unknown HSM parameter(s) {unknown}")
        return cls(**{**scaled, **overrides})

    @property
    def paper_step(self) -> float:
        """The paper method's explicit Euler step on grad V: dt on paper_grad_scale * grad V (the authors' code)."""
        return self.dt * self.paper_grad_scale

    def replace(self, **changes: Any) -> "HSMParams":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "HSMParams":
        if not isinstance(data, dict):
            raise HydraInputError(f"HSM parameters must be a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise HydraInputError(f"unknown HSM parameter(s) {unknown}; allowed: {sorted(known)}")
        return cls(**data)

    @classmethod
    def from_file(cls, path: str) -> "HSMParams":
        try:
            with open(path) as fh:
                data = json.load(fh)
        except FileNotFoundError:
            raise HydraInputError(f"parameter file {path!r} does not exist") from None
        except json.JSONDecodeError as exc:
            raise HydraInputError(f"parameter file {path!r} is not valid JSON: {exc}") from None
        return cls.from_dict(data.get("params", data) if isinstance(data, dict) else data)
