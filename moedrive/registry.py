"""Registries of the parts a driving policy is composed of (encoders, routers, experts) and of datasets.

A part is a class registered under a short name together with a dataclass holding its configuration. Hydra
config nodes select a part with ``name:`` and carry the dataclass' fields beside it::

    @register_router("my_router", config=MyRouterConfig)
    class MyRouter(Router): ...

Third-party packages register parts by exposing a module under the ``moedrive.plugins`` entry-point group;
the group is loaded on first use of any registry, so a plugin needs no import from the user. moedrive's own
parts are declared the same way, in :mod:`moedrive.parts` (named here as a string only): this module imports
nothing of ``moedrive.models`` or ``moedrive.data``, so the model modules can import it without a cycle.

A plugin that fails to import is recorded, not fatal at once: ``moedrive plugins list`` still lists everything
else and names it, and any other use of a registry fails with one message naming it and how to skip it
(``MOEDRIVE_DISABLE_PLUGINS=name`` or the config key ``plugins.disable=[name]``).
"""

from __future__ import annotations

import dataclasses
import difflib
import fnmatch
import importlib.metadata
import logging
import os
from collections.abc import Callable, Iterable, Mapping
from typing import Any, Generic, TypeVar

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "moedrive.plugins"
BUILTIN_PARTS_MODULE = "moedrive.parts"
DISABLE_ENV = "MOEDRIVE_DISABLE_PLUGINS"

T = TypeVar("T")


class RegistryError(KeyError):
    """Unknown or duplicate part names; the message is meant for the user."""

    def __str__(self) -> str:  # KeyError would otherwise print the message in quotes
        return str(self.args[0]) if self.args else ""


class PluginLoadError(ImportError):
    """A plugin entry point could not be imported; names the plugin."""


def resolve_target(target: str) -> Any:
    """The object ``"package.module:Qual.name"`` names (imports the module)."""
    module, _, attr = target.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split(".") if attr else ():
        obj = getattr(obj, part)
    return obj


class Entry(Generic[T]):
    """A registered part: its class and config dataclass, or where to import them from (declared parts).

    A declared entry (:meth:`Registry.declare`, moedrive's built-ins in :mod:`moedrive.parts`) knows its name,
    module, class name, base classes and a torch-free ``schema`` (a dataclass with the config's fields) without
    importing anything: listing parts, composing configs and shell completion stay light. ``cls`` and
    ``config_cls`` import the part's module on first access, which registers the real classes in this entry.
    """

    def __init__(
        self,
        name: str,
        cls: type[T] | None,
        config_cls: type | None,
        module: str,
        plugin: str | None,  # distribution that provided it, None for built-ins
        *,
        qualname: str | None = None,
        target: str | None = None,
        config_target: str | None = None,
        schema: type | None = None,
        bases: tuple[str, ...] | None = None,
    ) -> None:
        self.name = name
        self.module = module
        self.plugin = plugin
        self.qualname = qualname if qualname is not None else getattr(cls, "__qualname__", name)
        self.target = target if target is not None else f"{module}:{self.qualname}"
        self.config_target = config_target
        self._cls = cls
        self._config_cls = config_cls
        self._schema = schema
        self.bases = bases if bases is not None else _base_names(cls)

    def __repr__(self) -> str:
        return f"Entry({self.name!r}, {self.module}.{self.qualname}, plugin={self.plugin!r})"

    @property
    def cls(self) -> type[T]:
        """The part's class (or builder function); imports its module for a declared entry."""
        if self._cls is None:
            self._cls = resolve_target(self.target)
        return self._cls  # type: ignore[return-value]

    @property
    def config_cls(self) -> type:
        """The part's config dataclass (its ``__post_init__`` checks run when the part is built)."""
        if self._config_cls is None:
            if self.config_target is None:
                self.cls  # noqa: B018 - importing the module registers the config class here
            else:
                self._config_cls = resolve_target(self.config_target)
        assert self._config_cls is not None, f"{self.name}: no config class"
        return self._config_cls

    @property
    def schema_cls(self) -> type:
        """The dataclass whose fields type the part's Hydra node: the declared torch-free schema, else the
        config class itself."""
        return self._schema if self._schema is not None else self.config_cls

    @property
    def config_name(self) -> str:
        """The config class' name, without importing it."""
        if self.config_target is not None:
            return self.config_target.rpartition(":")[2].rpartition(".")[2]
        return self.config_cls.__name__

    def default_config(self) -> dict[str, Any]:
        """The part's configuration with every default, as a plain dict including ``name``."""
        cfg = dataclasses.asdict(self.config_cls())
        return {"name": self.name, **cfg}


def _base_names(cls: Any) -> tuple[str, ...]:
    """``module.Qualname`` of the class and its bases (compared by name: no base class needs importing)."""
    return tuple(f"{b.__module__}.{b.__qualname__}" for b in getattr(cls, "__mro__", ()))


_plugins_loaded = False
_loading_plugin: str | None = None
_disabled: set[str] = set()
_failures: dict[str, str] = {}  # entry-point name -> why it failed to load
_skipped: list[str] = []  # entry points not loaded because they are disabled


def disable_plugins(names: Iterable[str]) -> None:
    """Skip these plugins (entry-point or distribution names) when plugins are loaded.

    Adds to ``MOEDRIVE_DISABLE_PLUGINS``; the CLI calls it with the config key ``plugins.disable``. Takes effect
    at the next (forced) load.
    """
    _disabled.update(str(n).strip() for n in names if str(n).strip())


def disabled_plugins() -> set[str]:
    """Names skipped at load: ``disable_plugins(...)`` plus ``MOEDRIVE_DISABLE_PLUGINS`` (comma-separated)."""
    from_env = {n.strip() for n in os.environ.get(DISABLE_ENV, "").split(",") if n.strip()}
    return _disabled | from_env


_tolerate = False


def tolerate_plugin_failures(tolerate: bool = True) -> None:
    """Let registry lookups go on past plugins that failed to load (``moedrive plugins list`` reports them)."""
    global _tolerate
    _tolerate = tolerate


def plugin_failures() -> dict[str, str]:
    """Plugins that failed to load, by entry-point name, with the reason (empty when all loaded)."""
    load_plugins(strict=False)
    return dict(_failures)


def skipped_plugins() -> list[str]:
    """Entry points skipped because they are disabled."""
    load_plugins(strict=False)
    return list(_skipped)


def _failure_error() -> PluginLoadError:
    names = sorted(_failures)
    lines = "; ".join(_failures[n] for n in names)
    return PluginLoadError(
        f"{lines}. Skip it with {DISABLE_ENV}={','.join(names)} or the override plugins.disable=[{','.join(names)}]"
    )


def load_plugins(force: bool = False, strict: bool = True) -> list[str]:
    """Import moedrive's own parts, then every module under the ``moedrive.plugins`` entry-point group (once).

    Returns the entry-point names loaded. A plugin that fails to import is remembered; with ``strict`` (every
    registry lookup) it raises :class:`PluginLoadError` naming it and how to skip it, rather than disappearing
    silently. Disabled plugins (:func:`disabled_plugins`) are not imported at all.
    """
    global _plugins_loaded, _loading_plugin
    if _plugins_loaded and not force:
        if strict and _failures:
            raise _failure_error()
        return []
    _plugins_loaded = True
    _failures.clear()
    _skipped.clear()
    importlib.import_module(BUILTIN_PARTS_MODULE)  # its import registers the built-in parts
    disabled = disabled_plugins()
    loaded = []
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = ep.dist.name if ep.dist is not None else ep.name
        if ep.name in disabled or dist in disabled:
            log.info("moedrive plugin %r (from %s) disabled", ep.name, dist)
            _skipped.append(ep.name)
            continue
        _loading_plugin = dist
        before = {kind: set(reg._entries) for kind, reg in REGISTRIES.items()}
        try:
            ep.load()
            shadowing = _shadowed_preset(before)
            if shadowing:
                raise RegistryError(shadowing)
        except Exception as exc:  # noqa: BLE001 - reported with the plugin's name
            _failures[ep.name] = (
                f"moedrive plugin {ep.name!r} (from {dist}, entry point {ep.value!r}) failed to load: "
                f"{type(exc).__name__}: {exc}"
            )
            for kind, reg in REGISTRIES.items():  # none of a refused plugin's parts stays selectable
                for name in set(reg._entries) - before[kind]:
                    reg.unregister(name)
            continue
        finally:
            _loading_plugin = None
        loaded.append(ep.name)
    if strict and _failures:
        raise _failure_error()
    return loaded


#: The config groups of ``conf/`` (shipped as ``moedrive.conf``) whose YAML presets select a part of each
#: registry: a plugin part of the same name as one of these presets would be listed but never used (the YAML
#: wins in Hydra's group), so it is refused at discovery (:func:`_shadowed_preset`).
PRESET_GROUPS: dict[str, tuple[str, ...]] = {
    "encoders": ("model/image_encoder", "model/measurement_encoder"),
    "routers": ("model/router",),
    "experts": ("model/experts",),
    "datasets": ("data",),
}
CONFIG_PACKAGE = "moedrive.conf"


def builtin_presets(kind: str) -> dict[str, str]:
    """``name -> conf/<group>/<name>.yaml`` of the YAML presets in the config groups of registry ``kind``."""
    from importlib import resources

    root = resources.files(CONFIG_PACKAGE)  # conf/, shipped in every build as moedrive.conf
    presets: dict[str, str] = {}
    for group in PRESET_GROUPS.get(kind, ()):
        folder = root.joinpath(*group.split("/"))
        if not folder.is_dir():
            continue
        for item in folder.iterdir():
            if item.name.endswith(".yaml"):
                presets.setdefault(item.name[: -len(".yaml")], f"conf/{group}/{item.name}")
    return presets


def _shadowed_preset(before: Mapping[str, set[str]]) -> str | None:
    """The first part registered since ``before`` whose name is a built-in YAML preset's, as a message."""
    for kind, reg in REGISTRIES.items():
        added = sorted(set(reg._entries) - before[kind])
        if not added:
            continue
        presets = builtin_presets(kind)
        for name in added:
            if name in presets:
                entry = reg._entries[name]
                return (
                    f"{reg.kind} {name!r} ({entry.module}.{entry.qualname}) has the name of moedrive's "
                    f"built-in preset {presets[name]}, which would be used instead; rename the part"
                )
    return None


def name_matches(name: str, pattern: str) -> bool:
    """Glob match when ``pattern`` has ``*?[``, else case-insensitive substring match."""
    if any(c in pattern for c in "*?["):
        return fnmatch.fnmatchcase(name, pattern)
    return pattern.lower() in name.lower()


class Registry(Generic[T]):
    """A name -> part table with a structured config per part."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Entry[T]] = {}

    # -- registration -------------------------------------------------------------------------------------
    def register(self, name: str, config: type | None = None) -> Callable[[type[T]], type[T]]:
        """Class decorator registering ``cls`` under ``name`` with the dataclass ``config``."""

        def decorator(cls: type[T]) -> type[T]:
            config_cls = config if config is not None else getattr(cls, "Config", None)
            if config_cls is None or not dataclasses.is_dataclass(config_cls):
                raise TypeError(
                    f"{self.kind} {name!r} needs a dataclass config (config=... or a nested Config)"
                )
            if "name" in {f.name for f in dataclasses.fields(config_cls)}:
                raise TypeError(f"{self.kind} {name!r}: 'name' is reserved in part configs")
            if name in self._entries:
                old = self._entries[name]
                if old._cls is None and old.target == f"{cls.__module__}:{cls.__qualname__}":
                    old._cls, old._config_cls = cls, config_cls  # a declared part's module, now imported
                    old.bases = _base_names(cls)
                    return cls
                raise RegistryError(
                    f"duplicate {self.kind} name {name!r}: already registered by {old.module}.{old.qualname}"
                    f", registered again by {cls.__module__}.{cls.__qualname__}"
                )
            self._entries[name] = Entry(name, cls, config_cls, cls.__module__, _loading_plugin)
            return cls

        return decorator

    def declare(
        self,
        name: str,
        target: str,
        schema: type,
        *,
        config: str | None = None,
        bases: Iterable[str] = (),
    ) -> None:
        """Declare a part without importing it: ``target`` is ``"module:Class"`` (imported when the part is first
        built, where ``@register_...`` fills this entry in), ``schema`` a torch-free dataclass with the same
        fields as its config class (types and defaults), ``config`` the config class as ``"module:Class"`` when
        the target's module does not register it, ``bases`` the ``module.Class`` names of its base classes."""
        if name in self._entries:
            old = self._entries[name]
            if old.target == target:  # its module was imported first: its decorator registered it already
                old._schema = schema
                return
            raise RegistryError(
                f"duplicate {self.kind} name {name!r}: already registered by {old.module}.{old.qualname}"
                f", declared again as {target}"
            )
        module, _, qualname = target.partition(":")
        self._entries[name] = Entry(
            name,
            None,
            None,
            module,
            _loading_plugin,
            qualname=qualname,
            target=target,
            config_target=config,
            schema=schema,
            bases=(f"{module}.{qualname}", *bases),
        )

    def unregister(self, name: str) -> None:
        """Remove a part (used by tests that register throw-away parts)."""
        self._entries.pop(name, None)

    # -- lookup ---------------------------------------------------------------------------------------------
    def _ensure_loaded(self) -> None:
        load_plugins(strict=not _tolerate)

    def get(self, name: str) -> Entry[T]:
        self._ensure_loaded()
        try:
            return self._entries[name]
        except KeyError:
            known = sorted(self._entries)
            close = difflib.get_close_matches(name, known, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise RegistryError(
                f"unknown {self.kind} {name!r}.{hint} Known {self.kind}s: {', '.join(known)}"
            ) from None

    def list(self, pattern: str = "*") -> list[str]:
        """Registered names matching ``pattern``, sorted: a shell-style glob (``*aware``), or a substring
        (``rout`` matches ``random_routing``) when it has no glob characters."""
        self._ensure_loaded()
        return sorted(n for n in self._entries if name_matches(n, pattern))

    def entries(self) -> list[Entry[T]]:
        self._ensure_loaded()
        return [self._entries[n] for n in sorted(self._entries)]

    def __contains__(self, name: object) -> bool:
        self._ensure_loaded()
        return name in self._entries

    # -- building -------------------------------------------------------------------------------------------
    def config_from(self, node: Mapping[str, Any]) -> tuple[Entry[T], Any]:
        """Validate a config node (a mapping with ``name``) against the part's dataclass."""
        node = dict(node)
        if "name" not in node:
            raise RegistryError(f"{self.kind} config needs a 'name' key; got keys {sorted(node)}")
        entry = self.get(str(node.pop("name")))
        fields = {f.name for f in dataclasses.fields(entry.config_cls)}
        unknown = sorted(set(node) - fields)
        if unknown:
            raise RegistryError(
                f"{self.kind} {entry.name!r} has no option(s) {unknown}; its options are {sorted(fields)}"
            )
        return entry, entry.config_cls(**node)

    def build(self, node: Mapping[str, Any], **kwargs: Any) -> T:
        """Instantiate the part a config node names: ``cls(config, **kwargs)``."""
        entry, config = self.config_from(node)
        return entry.cls(config, **kwargs)


ENCODERS: Registry[Any] = Registry("encoder")
ROUTERS: Registry[Any] = Registry("router")
EXPERTS: Registry[Any] = Registry("expert")
DATASETS: Registry[Any] = Registry("dataset")

REGISTRIES: dict[str, Registry[Any]] = {
    "encoders": ENCODERS,
    "routers": ROUTERS,
    "experts": EXPERTS,
    "datasets": DATASETS,
}


def register_encoder(name: str, config: type | None = None) -> Callable[[type[T]], type[T]]:
    """Register an encoder (image or measurement) under ``name``."""
    return ENCODERS.register(name, config)


def register_router(name: str, config: type | None = None) -> Callable[[type[T]], type[T]]:
    """Register a router under ``name``."""
    return ROUTERS.register(name, config)


def register_expert(name: str, config: type | None = None) -> Callable[[type[T]], type[T]]:
    """Register an expert bank under ``name``."""
    return EXPERTS.register(name, config)


def register_dataset(name: str, config: type | None = None) -> Callable[[T], T]:
    """Register a dataset under ``name``: a class or function called ``(config, split) -> Dataset``.

    ``config`` is the dataclass of its options (the ``data.dataset`` node minus ``name``); ``split`` is
    ``train``, ``val`` or ``test``. Select it with ``data=<name>`` (no YAML needed).
    """
    return DATASETS.register(name, config)  # type: ignore[arg-type]
