"""Hyper-parameters read once from ``__init__``'s signature: get_params, set_params, clone.

A class names its hyper-parameters once, in its ``__init__`` signature, stores each
under its own name and lists the allowed values in ``_parameter_table`` (merged over
the base classes). Everything else is derived from those two, as in scikit-learn's
``BaseEstimator``: the names, the defaults, the values, the validation.

Example
-------
>>> from oscl_core.cluster.exemplar import ExemplarClusterer
>>> oc = ExemplarClusterer(omega=5)
>>> oc.get_params()["omega"], ExemplarClusterer.default_params()["omega"]
(5, 25)
>>> oc.set_params(q=0.5).q, oc.clone().get_params() == oc.get_params()
(0.5, True)
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any, ClassVar, Self

from ._validation import Flag, Options, Param, validate_params
from .exceptions import InvalidParameterError

__all__ = ["Estimator"]

Rule = Param | Options | Flag

_NAMED = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)


_SIGNATURES: dict[type, tuple[inspect.Parameter, ...]] = {}
_RULES: dict[type, dict[str, Rule]] = {}


def _signature(cls: type) -> tuple[inspect.Parameter, ...]:
    """The named parameters of ``cls.__init__``, in order (read once per class)."""
    if cls not in _SIGNATURES:
        params = inspect.signature(cls).parameters.values()  # __init__'s, without self
        _SIGNATURES[cls] = tuple(p for p in params if p.kind in _NAMED)
    return _SIGNATURES[cls]


def _rules(cls: type) -> dict[str, Rule]:
    """``_parameter_table`` of ``cls`` and its bases, the subclass's entries winning."""
    if cls not in _RULES:
        out: dict[str, Rule] = {}
        for klass in reversed(cls.__mro__):
            out.update(vars(klass).get("_parameter_table", {}))
        _RULES[cls] = out
    return _RULES[cls]


class Estimator:
    """The parameter contract every learner, clusterer and propagation rule shares.

    Class attributes a subclass may set:

    * ``_parameter_table``: the rule of each checked parameter (merged over the bases);
    * ``_components``: constructor arguments that are objects with parameters of
      their own (a learner's clusterer): left out of :meth:`get_params`, cloned
      by :meth:`clone`;
    * ``_fixed``: parameters the object's state is built for, which
      :meth:`set_params` refuses to change;
    * ``_attribute``: a parameter stored under another attribute name.
    """

    _parameter_table: ClassVar[Mapping[str, Rule]] = {}
    _components: ClassVar[tuple[str, ...]] = ()
    _fixed: ClassVar[frozenset[str]] = frozenset()
    _attribute: ClassVar[Mapping[str, str]] = {}

    @classmethod
    def _param_names(cls) -> tuple[str, ...]:
        return tuple(p.name for p in _signature(cls) if p.name not in cls._components)

    @classmethod
    def default_params(cls) -> dict[str, Any]:
        """The defaults of ``__init__``, by name (the one place they are written)."""
        return {
            p.name: p.default
            for p in _signature(cls)
            if p.name not in cls._components and p.default is not inspect.Parameter.empty
        }

    def get_params(self) -> dict[str, Any]:
        """The hyper-parameters, by name: ``type(self)(**get_params(), <components>)``
        builds an equivalent empty object."""
        names = self._param_names()
        return {name: getattr(self, self._attribute.get(name, name)) for name in names}

    def _validate(self) -> None:
        """Check the stored parameters against the table (called from ``__init__``)."""
        validate_params(_rules(type(self)), self.get_params())

    def set_params(self, **params: Any) -> Self:
        """Change hyper-parameters in place, checked as in ``__init__``; returns ``self``.

        Raises :class:`~oscl_core.exceptions.InvalidParameterError` for an unknown
        name, a value out of range, or a change of a parameter the state is built for.
        """
        unknown = set(params) - set(self._param_names())
        if unknown:
            raise InvalidParameterError(f"unknown parameters: {', '.join(sorted(unknown))}")
        current = self.get_params()
        merged = {**current, **params}
        rules = _rules(type(self))
        validate_params(rules, merged)
        for name in sorted(self._fixed & params.keys()):
            if params[name] != current[name]:
                raise InvalidParameterError(
                    f"{name} is fixed once a {type(self).__name__} exists (make a new one)"
                )
        for name, value in params.items():
            rule = rules.get(name)
            if isinstance(rule, Param):
                value = rule.kind(value)
            setattr(self, self._attribute.get(name, name), value)
        self._params_changed()
        return self

    def _params_changed(self) -> None:
        """Hook: rebuild what depends on the parameters after :meth:`set_params`."""
        return None

    def clone(self) -> Self:
        """A new, empty object with the same parameters (components cloned too)."""
        params = self.get_params()
        for name in self._components:
            part = getattr(self, name)
            params[name] = part.clone() if part is not None else None
        return type(self)(**params)
