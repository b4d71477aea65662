"""chi0.utils.config: the one way a config is read back from a dict, and every config follows the rule."""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
from dataclasses import dataclass, field

import pytest

import chi0
from chi0.utils.config import coerce, from_dict, to_dict


@dataclass(frozen=True)
class Inner:
    size: tuple[int, int] = (2, 3)
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if min(self.size) < 1:
            raise ValueError(f"size: expected positive, got {self.size}")


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    inner: Inner = field(default_factory=Inner)
    maybe: Inner | None = None
    steps: tuple[int, ...] = (1,)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        coerce(self, "steps", tuple(int(s) for s in self.steps))


def test_round_trip_rebuilds_nested_dataclasses_and_tuples():
    cfg = Outer(name="a", inner=Inner(size=(4, 5), names=("p", "q")), maybe=Inner(size=(1, 1)), steps=(3, 4),
                extra={"k": [1, 2]})
    as_json = {"name": "a", "inner": {"size": [4, 5], "names": ["p", "q"]}, "maybe": {"size": [1, 1], "names": []},
               "steps": [3, 4], "extra": {"k": [1, 2]}}
    assert to_dict(cfg) == {**as_json, "inner": {"size": (4, 5), "names": ("p", "q")},
                            "maybe": {"size": (1, 1), "names": ()}, "steps": (3, 4)}
    back = from_dict(Outer, as_json)
    assert back == cfg and isinstance(back.inner, Inner) and back.inner.size == (4, 5)
    assert from_dict(Outer, {"maybe": None}).maybe is None


def test_unknown_keys_are_named_with_the_class_and_where():
    with pytest.raises(ValueError, match=r"^run/config.json: Outer: unknown field\(s\) \['bogus', 'zz'\]; expected"):
        from_dict(Outer, {"zz": 1, "bogus": 2, "name": "n"}, where="run/config.json")
    with pytest.raises(ValueError, match=r"Outer\.inner: Inner: unknown field\(s\) \['colour'\]"):
        from_dict(Outer, {"inner": {"colour": "red"}})


def test_legacy_keys_only_when_named_and_defaults_for_missing_fields():
    with pytest.raises(ValueError, match="old"):
        from_dict(Inner, {"old": 1})
    assert from_dict(Inner, {"old": 1}, legacy=("old",)) == Inner()
    assert from_dict(Inner, {}, defaults={"names": ("a",)}).names == ("a",)
    assert from_dict(Inner, {"names": ["b"]}, defaults={"names": ("a",)}).names == ("b",)  # the file wins


def test_validation_runs_when_built_and_configs_do_not_change():
    with pytest.raises(ValueError, match="size: expected positive"):
        from_dict(Outer, {"inner": {"size": [0, 2]}})
    cfg = Outer()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.name = "y"  # type: ignore[misc]
    assert dataclasses.replace(cfg, steps=[5]).steps == (5,)  # built again: coerced and validated
    with pytest.raises(ValueError, match="not a dataclass|expected a mapping"):
        from_dict(Outer, {"inner": 3})


def _config_classes() -> list[type]:
    found = []
    for mod in pkgutil.walk_packages(chi0.__path__, "chi0."):
        if mod.name.endswith("__main__"):  # runs the CLI when imported
            continue
        try:
            module = importlib.import_module(mod.name)
        except ImportError:  # a module of an optional extra that is not installed
            continue
        for name, obj in vars(module).items():
            if (isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == module.__name__
                    and name.endswith("Config")):
                found.append(obj)
    return found


def test_every_config_class_is_frozen():
    classes = _config_classes()
    assert len(classes) >= 20  # the walk found the package's configs
    names = [c.__name__ for c in classes]
    assert len(names) == len(set(names)), f"two config classes share a name: {sorted(names)}"
    mutable = [f"{c.__module__}.{c.__name__}" for c in classes if not c.__dataclass_params__.frozen]
    assert not mutable, f"configs that can change after they are built: {mutable}"
