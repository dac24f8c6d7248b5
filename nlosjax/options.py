"""Typed, frozen options of the reconstruction methods.

Every method has one options class (a frozen dataclass deriving :class:`MethodOptions`, next to
the method, registered with it by :func:`nlosjax.reconstruction.register_method`). It is the
one description of the method's options: their names, types, defaults and meanings. From it

* :func:`nlosjax.reconstruct` / :func:`nlosjax.plan` check what a caller passes (unknown names,
  listing the known ones; values of the wrong type, naming the option) and fill in the
  defaults, so ``info["options"]`` — the instance itself — is complete by construction;
* the YAML run configurations (:mod:`nlosjax.config.schema`) read the same names, types and
  defaults.

An instance reads as a mapping (``opts["snr"]``, ``dict(opts)``, ``opts == {...}``) and
serialises to JSON (:meth:`MethodOptions.to_json`; ``nlosjax._json.to_jsonable``, which the
writers use, takes it as the mapping it is). One name means one thing across methods:
``falloff`` is the falloff weight of :func:`nlosjax.forward` / :func:`nlosjax.backproject` (in
the backprojection of ``bp``, ``fbp`` and the gram-* methods; the falloff LCT and f-k undo in
the data), ``interp`` their time kernel, ``pair_chunk`` their memory bound.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

from . import typed
from ._json import to_jsonable

__all__ = ["MethodOptions"]


@dataclasses.dataclass(frozen=True, eq=False)
class MethodOptions(Mapping):
    """Base of the options classes: a frozen dataclass that reads as a mapping.

    Subclasses set ``method`` (the registered name) and declare one field per option with its
    type hint and default; :meth:`of` builds one from keyword options, checking them.
    """

    method: ClassVar[str] = ""

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The option names, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        """``{option: default}``."""
        return {f.name: f.default for f in dataclasses.fields(cls)}

    @classmethod
    def of(cls, options: Mapping | None = None, **kw) -> MethodOptions:
        """The options of a call: ``options`` and ``kw`` checked against the fields (an unknown
        name or a value of the wrong type raises ``ValueError`` naming the option and the
        method), the others at their defaults."""
        given = {**dict(options or {}), **kw}
        unknown = sorted(set(given) - set(cls.names()))
        if unknown:
            raise ValueError(f"options: method {cls.method!r} does not take {unknown}; it takes "
                             f"{sorted(cls.names())}")
        try:
            return typed.build(cls, given)
        except typed.FieldError as exc:  # its key is the option's name
            raise ValueError(f"options: method {cls.method!r}: {exc}") from None

    def replace(self, **changes) -> MethodOptions:
        """A copy with ``changes`` (checked as :meth:`of` checks them)."""
        return type(self).of({**dict(self), **changes})

    # -- the mapping ---------------------------------------------------------------------------
    def __getitem__(self, name):
        if name not in self.names():
            raise KeyError(name)
        return getattr(self, name)

    def __iter__(self):
        return iter(self.names())

    def __len__(self):
        return len(self.names())

    def __eq__(self, other):
        if isinstance(other, Mapping):
            return dict(self.items()) == dict(other.items())
        return NotImplemented

    __hash__ = None  # a mapping (values such as kernel_options may be unhashable)

    def __repr__(self):
        inner = ", ".join(f"{k}={v!r}" for k, v in self.items())
        return f"{type(self).__name__}({inner})"

    def to_json(self) -> dict:
        """The options as plain JSON values (a Kernel object, an array: their JSON forms)."""
        return to_jsonable(dict(self))
