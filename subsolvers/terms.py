"""How a subsolver declares its terms: once, as a small checked dataclass.

Each subsolver defines ``@dataclass(frozen=True) class <Physics>Terms(Terms)``
whose fields are its switches and extra data (units in the field comments);
a ``None`` default means "decided from the mesh tags" and is resolved by the
subsolver. The constructor takes either such an object or a plain mapping of
the same names (what the builder and tests pass); an unknown name is an error
that lists the known ones, in every subsolver alike.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping


@dataclasses.dataclass(frozen=True)
class Terms:
    """Base of the per-subsolver term declarations."""

    #: subsolver name used in error messages; set by each subclass
    owner = "subsolver"

    @classmethod
    def known(cls) -> list:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def of(cls, terms: "Terms | Mapping | None"):
        """``terms`` as a ``cls``: None gives the defaults, a mapping is
        checked for unknown names, an instance is returned as it is."""
        if terms is None:
            return cls()
        if isinstance(terms, cls):
            return terms
        if not isinstance(terms, Mapping):
            raise TypeError(f"{cls.owner}: terms must be a {cls.__name__} or a mapping, "
                            f"not {type(terms).__name__}")
        unknown = sorted(set(terms) - set(cls.known()))
        if unknown:
            raise ValueError(f"{cls.owner}: unknown terms {unknown}; known: {cls.known()}")
        return cls(**dict(terms))

    def replace(self, **changes):
        """A copy with ``changes`` (e.g. the mesh-resolved defaults filled in)."""
        return dataclasses.replace(self, **changes)
