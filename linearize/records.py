"""A faster ``__init__`` for the frozen dataclasses built at every control step.

A frozen dataclass's generated ``__init__`` sets each field through
``object.__setattr__`` (its own ``__setattr__`` raises), and binding keyword arguments
on top of that costs about 0.3 µs a field: a step builds some 80 fields of such
records (the linearisation point, the subproblem, the solver's answer, the driver's
result, the ``StepResult``; here in ``linearize``, the half-planes and the Gauss–Newton
terms). ``fast_init`` gives a class an ``__init__`` with the same
signature that fills the instance's ``__dict__`` in one update. The instances are the
same as before: same fields, defaults and default factories, and still frozen (setting
an attribute raises), equal, hashable, printable and ``dataclasses.replace``-able.
"""

import dataclasses
import inspect

_FACTORY = object()  # a parameter left to its field's default_factory


def fast_init(cls: type) -> type:
    """Give the frozen dataclass ``cls`` an ``__init__`` that writes its fields at once.

    Parameters
    ----------
    cls : a dataclass (frozen, for the records) without slots, ``__post_init__``,
        ``InitVar`` or ``init=False`` fields: its ``__init__`` only stores its arguments

    Returns
    -------
    ``cls`` itself, its ``__init__`` replaced.
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"{cls!r}: fast_init needs a dataclass")
    fields = dataclasses.fields(cls)
    arguments = list(inspect.signature(cls.__init__).parameters)[1:]
    if (
        hasattr(cls, "__post_init__")
        or "__slots__" in cls.__dict__
        or arguments != [f.name for f in fields]  # init=False fields or InitVars
    ):
        raise TypeError(f"{cls.__name__}: fast_init takes a dataclass that only stores fields")
    scope: dict = {"_FACTORY": _FACTORY}
    signature, factories = [], []
    for f in fields:
        if f.default is not dataclasses.MISSING:
            scope[f"_default_{f.name}"] = f.default
            signature.append(f"{f.name}=_default_{f.name}")
        elif f.default_factory is not dataclasses.MISSING:
            scope[f"_factory_{f.name}"] = f.default_factory
            signature.append(f"{f.name}=_FACTORY")
            factories.append(
                f"    if {f.name} is _FACTORY:\n        {f.name} = _factory_{f.name}()\n"
            )
        else:
            signature.append(f.name)
    stored = ", ".join(f"{f.name!r}: {f.name}" for f in fields)
    source = (
        f"def __init__(self, {', '.join(signature)}):\n"
        + "".join(factories)
        + f"    self.__dict__.update({{{stored}}})\n"
    )
    exec(source, scope)
    init = scope["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__
    cls.__init__ = init
    return cls


__all__ = ["fast_init"]
