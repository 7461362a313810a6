"""The config schema every model shares with its Rust side: a dataclass
written as sorted JSON into the weight file's header, read back refusing
unknown keys (the Rust structs use `deny_unknown_fields` alike)."""

from __future__ import annotations

import json
from dataclasses import asdict, fields


class JsonConfig:
    """Mixin for config dataclasses: `to_json`, and `from_dict` that refuses
    unknown keys, builds nested configs named in `NESTED` and validates."""

    NESTED: dict = {}

    def validate(self):
        return self

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict):
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
        d = dict(d)
        for name, sub in cls.NESTED.items():
            if name in d and isinstance(d[name], dict):
                d[name] = sub.from_dict(d[name])
        return cls(**d).validate()
