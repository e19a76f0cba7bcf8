"""DATAFLOW.toml: where the operators run (docs/contract.md §4, docs/dataflow.md).

A dataflow names its machines, the operators each runs (kind, instance name,
parameters), each machine's bus, and the SESSION.toml it serves. Parsed with
msgspec, unknown fields refused. ``validate`` builds every core (cores have no
side effects in their constructors) and refuses a dataflow whose inputs match
no output, naming the machine, the operator and the key (dora's ``validate``);
``build_machine`` builds one machine's, all that ``up`` checks.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import msgspec

from pipeline import keys
from pipeline.bus import BusOptions
from pipeline.core import Context, Core
from pipeline.registry import factory


class BusSpec(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = []
    connect: list[str] = []
    zenoh_config: str | None = None  # relative to the dataflow file


class OperatorSpec(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    name: str
    kind: str
    params: dict[str, Any] = {}
    site: str | None = None
    subject: str | None = None
    isolate: bool = False  # run in a child process of its own, restarted when it dies
    restart: Literal["on-failure", "never"] = "on-failure"


class MachineSpec(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    bus: BusSpec = BusSpec()
    operators: list[OperatorSpec] = []
    site: str | None = None
    subject: str | None = None
    state_dir: str = "state"  # relative to the dataflow file


class Dataflow(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    site: str
    subject: str
    machines: dict[str, MachineSpec]
    version: int = 1
    session: str | None = None  # the SESSION.toml this dataflow serves
    #: key expressions published (or liveliness tokens declared) by something
    #: outside this file (another subject's hub, a tool): inputs that match
    #: them are not dangling
    external: list[str] = []


@dataclass(frozen=True)
class Loaded:
    dataflow: Dataflow
    path: Path

    @property
    def base_dir(self) -> Path:
        return self.path.parent

    def machine(self, name: str) -> MachineSpec:
        try:
            return self.dataflow.machines[name]
        except KeyError:
            names = ", ".join(self.dataflow.machines) or "none"
            raise ValueError(f"{self.path}: no machine {name!r} (machines: {names})") from None

    def context(self, machine: str, op: OperatorSpec) -> Context:
        m = self.machine(machine)
        df = self.dataflow
        session = str(self.base_dir / df.session) if df.session else None
        return Context(
            site=op.site or m.site or df.site,
            subject=op.subject or m.subject or df.subject,
            session_file=session,
            base_dir=str(self.base_dir),
            state_dir=str(self.base_dir / m.state_dir),
        )

    def build(self, machine: str, op: OperatorSpec) -> Core:
        try:
            return factory(op.kind)(op.name, dict(op.params), self.context(machine, op))
        except (ValueError, msgspec.ValidationError) as e:
            raise ValueError(f"machine {machine!r} operator {op.name!r}: {e}") from None

    def bus(self, machine: str) -> BusOptions:
        spec = self.machine(machine).bus
        config = str(self.base_dir / spec.zenoh_config) if spec.zenoh_config else None
        return BusOptions(
            mode=spec.mode,
            listen=tuple(spec.listen),
            connect=tuple(spec.connect),
            config_file=config,
        )


def load(path: str | Path) -> Loaded:
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from None
    try:
        df = msgspec.convert(raw, Dataflow)
    except msgspec.ValidationError as e:
        raise ValueError(f"{path}: {e}") from None
    for name in df.machines:
        keys.chunk(name, "machine name")
    for expr in df.external:
        try:
            keys.keyexpr(expr, "external")
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    return Loaded(df, path)


def _check_names(loaded: Loaded, machines: list[str]) -> None:
    """Operator names are key chunks, each used once per site and subject."""
    names: dict[tuple[str, str, str], str] = {}
    for machine in machines:
        for op in loaded.machine(machine).operators:
            keys.chunk(op.name, "operator name")
            ctx = loaded.context(machine, op)
            where = (ctx.site, ctx.subject, op.name)
            if where in names:
                raise ValueError(
                    f"operator name {op.name!r} is used twice for {ctx.site}/{ctx.subject} "
                    f"(machines {names[where]!r} and {machine!r})"
                )
            names[where] = machine


def build_machine(loaded: Loaded, machine: str) -> list[Core]:
    """Build one machine's cores (kinds, parameters and names checked): what
    ``up`` checks. Not the other machines': their modules (the estimation's
    numba) and their files (sessions) are theirs, and the wiring between
    machines is ``validate``'s."""
    _check_names(loaded, [machine])
    return [loaded.build(machine, op) for op in loaded.machine(machine).operators]


def validate(loaded: Loaded) -> dict[str, list[Core]]:
    """Build every core and check the wiring; returns the cores per machine."""
    _check_names(loaded, list(loaded.dataflow.machines))
    cores = {machine: build_machine(loaded, machine) for machine in loaded.dataflow.machines}
    outputs = list(loaded.dataflow.external)
    alive: list[str] = []
    for machine, spec in loaded.dataflow.machines.items():
        for op, core in zip(spec.operators, cores[machine], strict=True):
            outputs.extend(core.outputs())
            ctx = loaded.context(machine, op)
            alive.append(keys.alive(ctx.site, ctx.subject, op.name))
    for machine, spec in loaded.dataflow.machines.items():
        for op, core in zip(spec.operators, cores[machine], strict=True):
            inputs = core.inputs()
            for inp in inputs:
                if inp.kind == "query" or inp.optional:
                    continue
                pool = [*alive, *loaded.dataflow.external] if inp.kind == "liveliness" else outputs
                # fed by a producer of it, or of its /batch form where the core
                # takes that too (an optional input: IMU drivers with batch_ms)
                wanted = [inp.keyexpr]
                if inp.kind == "sample":
                    bkey = keys.batch(inp.keyexpr)
                    wanted += [
                        o.keyexpr
                        for o in inputs
                        if o.optional and o.kind == "sample" and keys.intersects(o.keyexpr, bkey)
                    ]
                if not any(keys.intersects(w, out) for w in wanted for out in pool):
                    what = "liveliness token" if inp.kind == "liveliness" else "output"
                    raise ValueError(
                        f"machine {machine!r} operator {op.name!r}: input {inp.keyexpr} "
                        f"matches no {what} in the dataflow"
                    )
    return cores
