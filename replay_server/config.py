"""A table's settings, and the `--table` / `--tables-file` forms that name more tables.

One server holds several tables. The default table (name "") takes the
top-level flags and lives in the data dir itself, so a data dir written before
tables existed opens unchanged; table NAME lives in DATA_DIR/tables/NAME and
takes the top-level flags too, but for the settings its own spec overrides:

    --table NAME:KEY=VALUE[,KEY=VALUE...]      e.g. --table impala:capacity_steps=20000,sampling=queue
    --tables-file tables.toml                  [tables.impala]
                                               capacity_steps = 20000
                                               sampling = "queue"

KEY is a TableConfig field (capacity_steps, admission, sampling, seed, ...;
dashes or underscores); `field` (repeatable, NAME:DTYPE:SHAPE) fixes the
signature like the top-level --field.
"""

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from replay_server.admission import ADMISSIONS
from replay_server.sampling import SAMPLINGS
from replay_server.tensors import RESERVED_FIELDS, Signature, parse_field_spec

TABLE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
TABLES_DIR = "tables"
MAX_TABLES = 64
MAX_COUNT = 2**53  # integer settings: far beyond any real table, within int64 and float64


@dataclass(frozen=True)
class TableConfig:
    capacity_steps: int
    admission: str = "fifo"
    sampling: str = "uniform"
    seed: int = 0
    recent_fraction: float = 0.5
    reward_temperature: float = 1.0
    reward_field: str = "reward"
    coverage_field: str = "obs"
    samples_per_insert: float = 0.0
    min_steps: int = 0
    fsync: bool = True
    allow_nonfinite: bool = False
    snapshot_every: int = 1000  # journal records between automatic snapshots
    # Request bounds (documented in the README's contract section).
    max_sample_rows: int = 4096
    max_batch_bytes: int = 1 << 30
    max_metadata_keys: int = 32
    max_metadata_bytes: int = 4096
    stage_factor: float = 2.0  # a stream stages <= factor x capacity bytes + one episode
    dedup_window: int = 10_000  # insert ids remembered for exactly-once retries
    max_staged_bytes: int = 4 << 30  # all open insert streams together, whatever the signature
    signature: Signature | None = field(default=None, compare=False)

    def __post_init__(self):
        checks = {
            "capacity_steps": 0 < self.capacity_steps <= MAX_COUNT,
            "admission": self.admission in ADMISSIONS,
            "sampling": self.sampling in SAMPLINGS,
            "recent_fraction": 0.0 <= self.recent_fraction <= 1.0,
            "reward_temperature": self.reward_temperature > 0,
            "samples_per_insert": self.samples_per_insert >= 0,
            "min_steps": 0 <= self.min_steps <= self.capacity_steps,
            "snapshot_every": 0 < self.snapshot_every <= MAX_COUNT,
            "max_sample_rows": 0 < self.max_sample_rows <= MAX_COUNT,
            "max_batch_bytes": 0 < self.max_batch_bytes <= MAX_COUNT,
            "max_metadata_keys": 0 <= self.max_metadata_keys <= MAX_COUNT,
            "max_metadata_bytes": 0 <= self.max_metadata_bytes <= MAX_COUNT,
            "stage_factor": self.stage_factor > 0,
            "dedup_window": 0 <= self.dedup_window <= MAX_COUNT,
            "max_staged_bytes": 0 < self.max_staged_bytes <= MAX_COUNT,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name}: invalid value {getattr(self, name)!r}"
                                 + _CHOICES.get(name, ""))
        if self.signature is not None:
            for name in RESERVED_FIELDS:
                if name in self.signature:
                    raise ValueError(f"field: the name {name!r} is reserved (sampled batches "
                                     "carry it)")
            for name, option in self.fields_read().items():
                if name not in self.signature:
                    raise ValueError(f"{option}: field {name!r} is not in the signature "
                                     f"{sorted(self.signature)}")

    def fields_read(self) -> dict[str, str]:
        """{field: the option naming it} for the fields admission and sampling read."""
        return {**({self.coverage_field: "coverage_field"} if self.admission == "coverage" else {}),
                **({self.reward_field: "reward_field"} if self.sampling == "reward" else {})}

    def selector(self):
        options = {"recent": {"fraction": self.recent_fraction},
                   "reward": {"temperature": self.reward_temperature}}
        return SAMPLINGS[self.sampling](**options.get(self.sampling, {}))


_CHOICES = {"admission": f"; choose from {sorted(ADMISSIONS)}",
            "sampling": f"; choose from {sorted(SAMPLINGS)}",
            "min_steps": "; must be between 0 and capacity_steps"}


def check_table_name(name: str, what: str = "table") -> str:
    if name and not TABLE_NAME.fullmatch(name):
        raise ValueError(f"{what}: {name!r} is not a table name (1-64 of A-Z a-z 0-9 _ . -, "
                         "starting with a letter or digit)")
    return name


def table_dir(data_dir: Path, name: str) -> Path:
    return data_dir / TABLES_DIR / name if name else data_dir


def parse_table_flag(text: str) -> tuple[str, dict]:
    """`NAME:KEY=VALUE,...` -> (name, raw settings)."""
    name, sep, spec = text.partition(":")
    check_table_name(name, "table")
    if not name:
        raise ValueError(f"table: {text!r} needs a name (NAME:KEY=VALUE,...); the default "
                         "table takes the top-level flags")
    settings: dict = {}
    for item in filter(None, spec.split(",")) if sep else ():
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"table: {item!r} in {text!r} is not KEY=VALUE")
        key = key.strip().replace("-", "_")
        if key == "field":
            settings.setdefault("field", []).append(value)
        elif key in settings:
            raise ValueError(f"table: {name!r} sets {key} twice")
        else:
            settings[key] = value
    return name, settings


def load_tables_file(path: Path) -> dict[str, dict]:
    """{name: raw settings} from a TOML file's [tables.NAME] sections."""
    try:
        document = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"tables_file: cannot read {path}: {e}") from None
    unknown = set(document) - {"tables"}
    tables = document.get("tables", {})
    if unknown or not isinstance(tables, dict):
        raise ValueError(f"tables_file: {path} may hold only [tables.NAME] sections, "
                         f"found {sorted(unknown) or type(tables).__name__}")
    for name, settings in tables.items():
        check_table_name(name, f"tables_file: [tables.{name}]")
        if not name or not isinstance(settings, dict):
            raise ValueError(f"tables_file: [tables.{name!r}] must be a named table of settings")
    return {name: {k.replace("-", "_"): v for k, v in settings.items()}
            for name, settings in tables.items()}


def table_config(base: dict, settings: dict, name: str) -> TableConfig:
    """`base` (the top-level flags, as TableConfig keywords) overridden by a table's settings,
    values converted to each field's type; errors name the table and the key."""
    kinds = {f.name: f.type for f in dataclasses.fields(TableConfig)}
    values = dict(base)
    for key, raw in settings.items():
        where = f"table {name!r}: {key}"
        if key == "field":
            specs = [raw] if isinstance(raw, str) else raw
            if not isinstance(specs, list) or not all(isinstance(s, str) for s in specs):
                raise ValueError(f"{where}: expected NAME:DTYPE:SHAPE strings")
            values["signature"] = dict(parse_field_spec(s) for s in specs) or None
        elif key not in kinds or key == "signature":
            raise ValueError(f"{where}: unknown setting; choose from "
                             f"{sorted(set(kinds) - {'signature'} | {'field'})}")
        else:
            values[key] = _convert(raw, kinds[key], where)
    try:
        return TableConfig(**values)
    except ValueError as e:
        raise ValueError(f"table {name!r}: {e}" if name else str(e)) from None


def _convert(raw, kind: type, where: str):
    if isinstance(raw, bool) != (kind is bool) and not isinstance(raw, str):
        raise ValueError(f"{where}: expected {kind.__name__}, got {raw!r}")
    if isinstance(raw, kind):
        return raw
    if not isinstance(raw, str) and not (kind is float and isinstance(raw, int)):
        raise ValueError(f"{where}: expected {kind.__name__}, got {raw!r}")
    try:
        if kind is bool:
            return {"true": True, "false": False, "1": True, "0": False}[str(raw).lower()]
        return kind(raw)
    except (KeyError, ValueError):
        raise ValueError(f"{where}: expected {kind.__name__}, got {raw!r}") from None
