"""The ``[run]`` table of ``anfc simulate --config``: which controller, which reference, which x0.

    [run]
    controller = "anfc"               # a registered controller (anfc_jax.sim.controllers)
    case = "case1"                    # a paper case, or instead a reference table:
    reference = { kind = "sine", amplitude = 7.0, period = 4.0, phase = 0.0, ramp = 1.0 }
    # kind = "multisine": amplitudes, periods, phases (lists), ramp
    # kind = "chirp": amplitude, f0, f1 (Hz), T (s), ramp
    # kind = "p2p": moves = [[t0, duration, dx], ...], offset
    x0 = [0.0, 0.0, 0.0, 0.0]         # initial [θl, θ̇l, θm, θ̇m]

Checked with the same ``Field`` rules and messages as a preset. A reference's ``ramp``
defaults to the preset's (``sim.ramp``).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

from ..sim import controllers, references
from .fields import check_keys, check_table, choice, number, numbers_list, rows, string, vector

_RAMP = number(">= 0", "s", note="0 = raw")
REFERENCE = {
    "sine": {"amplitude": number(unit="rad", default=7.0), "period": number("> 0", "s", default=4.0),
             "phase": number(unit="rad", default=0.0), "ramp": _RAMP},
    "multisine": {"amplitudes": numbers_list(references.N_SINES, unit="rad"),
                  "periods": numbers_list(references.N_SINES, "> 0", "s"),
                  "phases": numbers_list(references.N_SINES, unit="rad"), "ramp": _RAMP},
    "chirp": {"amplitude": number(unit="rad", default=1.0), "f0": number(">= 0", "Hz", default=0.1),
              "f1": number(">= 0", "Hz", default=2.0), "T": number("> 0", "s", default=10.0), "ramp": _RAMP},
    "p2p": {"moves": rows(references.N_MOVES, (number(unit="s"), number("> 0", "s"), number(unit="rad")),
                          "[t0, duration, dx]"),
            "offset": number(unit="rad", default=0.0)},
    "file": {"path": string(doc="CSV (t, x_d[, xd_dot]; .csv.gz too) or NPZ; relative to the working directory")},
}
REQUIRED = {"multisine": ("amplitudes", "periods"), "p2p": ("moves",), "file": ("path",)}


def run_fields() -> dict:
    """The rules of [run] (controller names come from the registry at call time)."""
    return {"controller": choice(controllers.names()), "case": choice(references.PAPER_CASES),
            "reference": None, "x0": vector(4, broadcast=False, note="[θl, θ̇l, θm, θ̇m]")}


@dataclasses.dataclass(frozen=True)
class Reference:
    kind: str
    values: tuple  # ((key, checked value), ...) of the given keys

    def build(self, ramp: float) -> references.RefParams:
        """The reference pytree; ``ramp`` (the preset's) unless the table gives its own."""
        v = {k: f.default for k, f in REFERENCE[self.kind].items()}
        v.update({"ramp": ramp, "phases": None}, **dict(self.values))
        if self.kind == "sine":
            return references.sine(v["amplitude"], v["period"], v["phase"], ramp=v["ramp"])
        if self.kind == "multisine":
            return references.multisine(v["amplitudes"], v["periods"], v["phases"], ramp=v["ramp"])
        if self.kind == "chirp":
            return references.chirp(v["amplitude"], v["f0"], v["f1"], v["T"], ramp=v["ramp"])
        if self.kind == "file":
            from ..sim import ref_table
            return ref_table.load(v["path"])
        return references.point_to_point(v["moves"], v["offset"])


@dataclasses.dataclass(frozen=True)
class RunSpec:
    controller: str = "anfc"
    case: str = "case1"  # used when there is no reference table
    reference: Optional[Reference] = None
    x0: Optional[tuple] = None  # [θl, θ̇l, θm, θ̇m]; None = at rest at the reference

    def ref(self, ramp: float) -> references.RefParams:
        return self.reference.build(ramp) if self.reference else references.paper_case(self.case, ramp)


def parse_reference(d, where: str = "run.reference") -> Reference:
    check_table(where, d)
    kind = choice(REFERENCE).check(f"{where}.kind", d.get("kind"))
    rules = REFERENCE[kind]
    check_keys(where, d, ("kind", *rules), what=f"a {kind} reference")
    for key in REQUIRED.get(kind, ()):
        if key not in d:
            raise ValueError(f"{where}.{key} is required for kind {kind!r}")
    values = {k: rules[k].check(f"{where}.{k}", v) for k, v in d.items() if k != "kind"}
    if kind == "multisine":
        n = len(values["amplitudes"])
        for key in ("periods", "phases"):
            if key in values and len(values[key]) != n:
                raise ValueError(f"{where}.{key} must have as many entries as amplitudes ({n}), "
                                 f"got {list(values[key])}")
    return Reference(kind, tuple(values.items()))


def parse_run(d, controller: Optional[str] = None, case: Optional[str] = None) -> RunSpec:
    """The checked [run] table; ``controller`` / ``case`` (command-line options) override it, and a
    case given on the command line replaces the table's reference."""
    check_table("run", d)
    rules = run_fields()
    check_keys("run", d, rules, what="--config")
    if "reference" in d and "case" in d:
        raise ValueError("[run] takes either case or reference, not both")
    kw = {k: rules[k].check(f"run.{k}", v) for k, v in d.items() if k != "reference"}
    if "reference" in d:
        kw["reference"] = parse_reference(d["reference"])
    if controller is not None:
        kw["controller"] = rules["controller"].check("--controller", controller)
    if case is not None:
        kw["case"] = rules["case"].check("--case", case)
        kw["reference"] = None
    return RunSpec(**kw)
