"""One entry of an estimator's ``values`` array, read (and written) as an attribute.

The corrections (:mod:`.adaptive`), the CUSUM (:mod:`.sequential`) and the local scale
(:mod:`.scale`) keep their state in a small float64 array ``values`` that the compiled online
step (:mod:`.online_tests`) updates in place; :class:`Slot` gives each entry its name.

>>> class Two:
...     up = Slot(0)
...     n = Slot(1, int)
...     def __init__(self):
...         self.values = [0.5, 3.0]
>>> t = Two(); t.up = 2.0
>>> t.up, t.n, t.values
(2.0, 3, [2.0, 3.0])
"""

from __future__ import annotations

from typing import Any


class Slot:
    """``obj.values[index]`` as ``kind`` (``float`` or ``int``); assignable unless
    ``readonly`` (for entries that must change together, such as a correction's ``x`` and
    ``c = exp(x)``)."""

    def __init__(
        self, index: int, kind: type = float, doc: str | None = None, readonly: bool = False
    ) -> None:
        self.index = index
        self.kind = kind
        self.readonly = readonly
        self.__doc__ = doc

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        return self.kind(obj.values[self.index])

    def __set__(self, obj: Any, value: float) -> None:
        if self.readonly:
            raise AttributeError(f"values[{self.index}] is read-only here")
        obj.values[self.index] = value
