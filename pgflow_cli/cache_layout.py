"""Objects as numbers for the disk cache: arrays apart, everything else as a JSON layout, no code either way.

:func:`to_layout` turns an object into a JSON-ready layout and appends its
numpy arrays to a list (the cache stores them as ``.npz`` members, read back
with ``allow_pickle=False``); :func:`from_layout` rebuilds the object from
the two.  What a layout can hold: None, bools, ints, floats (exact, as hex),
strings, bytes, numpy arrays and scalars of numeric or boolean dtype, tuples,
lists, dicts, pydantic models (their validated fields) and instances of
pgflow's own classes (``pgflow_cli.*``, as their attributes).  Rebuilding an
instance looks its class up among the modules already imported, creates it
with ``object.__new__`` and sets its attributes: the layout chooses data,
never code to run (no pickle, no import, no constructor, no ``__setstate__``).
"""

from __future__ import annotations

import sys

import numpy as np

#: where the classes a layout may name must live
_OWN_PACKAGE = "pgflow_cli."


class LayoutError(ValueError):
    """An object that has no layout, or a layout that names what it may not."""


def _class_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _own_class(name: object) -> type:
    """The class a layout names (``module:qualname``), if it is pgflow's own and already imported."""
    module_name, _, qualname = str(name).partition(":")
    module = sys.modules.get(module_name)
    if not module_name.startswith(_OWN_PACKAGE) or module is None:
        raise LayoutError(f"class {str(name)[:80]!r} is not one of pgflow's imported modules'")
    found: object = module
    for part in qualname.split("."):
        found = getattr(found, part, None)
    if not isinstance(found, type) or _class_name(found) != name:
        raise LayoutError(f"{str(name)[:80]!r} is not a class")
    return found


def _attributes(obj: object) -> dict[str, object]:
    values = dict(getattr(obj, "__dict__", {}))
    for cls in type(obj).__mro__:
        for slot in getattr(cls, "__slots__", ()):
            if slot not in ("__dict__", "__weakref__") and hasattr(obj, slot):
                values[slot] = getattr(obj, slot)
    return values


def to_layout(obj: object, arrays: list[np.ndarray], _shared: dict | None = None) -> object:
    """The layout of ``obj`` (JSON-ready); its arrays are appended to ``arrays``.  LayoutError if it has none.

    An array the object holds in several places is stored once, and comes back as one array held in those
    places (a solver's factors and the tuple of them a compiled kernel is handed, say).
    """
    shared = {} if _shared is None else _shared       # id(array) -> (its index, the array: kept alive meanwhile)
    if obj is None or isinstance(obj, bool):
        return obj
    if isinstance(obj, np.ndarray) and id(obj) in shared:
        return {"a": shared[id(obj)][0]}
    if isinstance(obj, (np.ndarray, np.generic)):
        array = np.asarray(obj)
        if array.dtype.kind not in "biufc":
            raise LayoutError(f"cannot lay out an array of dtype {array.dtype}")
        arrays.append(array if array.flags.c_contiguous else array.copy(order="C"))   # 0-d stays 0-d
        if isinstance(obj, np.ndarray):
            shared[id(obj)] = (len(arrays) - 1, obj)
        return {"a" if isinstance(obj, np.ndarray) else "g": len(arrays) - 1}
    if isinstance(obj, int):
        return {"i": str(obj)}
    if isinstance(obj, float):
        return {"f": obj.hex()}
    if isinstance(obj, str):
        return {"s": obj}
    if isinstance(obj, (bytes, bytearray)):
        arrays.append(np.frombuffer(bytes(obj), dtype=np.uint8))
        return {"y": len(arrays) - 1}
    if isinstance(obj, (tuple, list)):
        return {"t" if isinstance(obj, tuple) else "l": [to_layout(item, arrays, shared) for item in obj]}
    if isinstance(obj, dict):
        return {"d": [[to_layout(k, arrays, shared), to_layout(v, arrays, shared)] for k, v in obj.items()]}
    cls = type(obj)
    if not cls.__module__.startswith(_OWN_PACKAGE):
        raise LayoutError(f"cannot lay out a {cls.__module__}.{cls.__qualname__}")
    if hasattr(cls, "model_validate"):   # a pydantic model: its fields, validated again when read
        return {"m": _class_name(cls), "v": to_layout(obj.model_dump(), arrays, shared)}
    return {"o": _class_name(cls),
            "v": {name: to_layout(value, arrays, shared) for name, value in _attributes(obj).items()}}


def from_layout(layout: object, arrays: dict[str, np.ndarray]) -> object:
    """The object ``layout`` describes; ``arrays`` maps ``a0``, ``a1``, ... to the stored arrays."""
    if layout is None or isinstance(layout, bool):
        return layout
    if not isinstance(layout, (dict, list)) or (isinstance(layout, dict) and len(layout) not in (1, 2)):
        raise LayoutError(f"unexpected layout node {str(layout)[:40]!r}")
    tag, value = next(iter(layout.items()))
    if tag in ("a", "g", "y"):
        array = arrays[f"a{int(value)}"]
        return array if tag == "a" else array[()] if tag == "g" else array.tobytes()
    if tag == "i":
        return int(value)
    if tag == "f":
        return float.fromhex(value)
    if tag == "s":
        return str(value)
    if tag in ("t", "l"):
        items = [from_layout(item, arrays) for item in value]
        return tuple(items) if tag == "t" else items
    if tag == "d":
        return {from_layout(k, arrays): from_layout(v, arrays) for k, v in value}
    if tag == "m":
        return _own_class(value).model_validate(from_layout(layout["v"], arrays))
    if tag == "o":
        cls = _own_class(value)
        obj = object.__new__(cls)
        for name, item in layout["v"].items():
            object.__setattr__(obj, str(name), from_layout(item, arrays))
        return obj
    raise LayoutError(f"unknown layout tag {str(tag)[:8]!r}")
