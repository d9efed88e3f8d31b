"""Composing the app config as the command line does, and reporting every problem of a command line at once.

:func:`check_command_line` parses ``python -m vg3s`` arguments with Hydra's own override parser, checks every
group choice (plugins through the registry, with close matches; a ``+`` it lacks or has too many: ``adapter=hgfa``
for a group without a default, ``+data=...`` for one with a default; an unknown group), every key (unknown keys,
with close matches) and every value (its type, then the value rules of :mod:`vg3s.registry.schema`) against the
schema, and raises one :class:`~vg3s.errors.ConfigError` listing them all, each naming its fix -- so Hydra's own
``ConfigCompositionException`` never reaches the user. :func:`expand_seeds` turns the ``seeds=N`` shorthand into
``seed=0,...,N-1``. :func:`compose` is the checked composition every Python
path uses (tests, the API, the subcommands).
"""

from __future__ import annotations

import contextlib
import re
from typing import Any

from hydra._internal.utils import get_args_parser
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Transformer, ValueType
from hydra.errors import HydraException
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from vg3s.errors import ConfigError, PluginError, VG3SError
from vg3s.suggest import close_matches

from . import get_plugin, plugin_group
from .hydra import compose_raw, conf_dir, plugin_problem, register_configs, root_settings
from .schema import check, close_match, first_line, validate

__all__ = ["compose", "check_command_line", "expand_seeds"]


def compose(overrides: list[str] | None = None, config_name: str = "config") -> DictConfig:
    """The app config as ``python -m vg3s OVERRIDES`` composes it, checked: a
    :class:`~vg3s.errors.ConfigError` / :class:`~vg3s.errors.PluginError` names every problem at once."""
    overrides = list(overrides or [])
    try:
        cfg = compose_raw(overrides, config_name)
    except (HydraException, OmegaConfBaseException):
        check_command_line(overrides)  # vg3s's own report of every problem
        raise  # a problem only Hydra knows of
    return check(cfg, what="config")


def _values(override: Any) -> list[Any]:
    """The values an override assigns: one, or each of a ``choice(...)`` / ``a,b`` / ``range(...)`` sweep."""
    if not override.is_sweep_override():
        return [override.value()]
    if override.value_type == ValueType.INTERVAL_SWEEP:
        sweep = override.value()
        return [sweep.start, sweep.end]
    if override.value_type == ValueType.GLOB_CHOICE_SWEEP:
        return []  # only meaningful for groups, whose options are checked by name
    return list(override.sweep_iterator(transformer=Transformer.identity))


def _group_options(group: str) -> set[str]:
    """The names ``group=NAME`` takes: the YAML files of ``conf/<group>/`` and the ConfigStore entries."""
    names = {p.stem for p in (conf_dir() / group).glob("*.yaml")}
    with contextlib.suppress(OSError):  # no ConfigStore entries in this group
        names |= {n.removesuffix(".yaml") for n in ConfigStore.instance().list(group)}
    return names


def _groups() -> set[str]:
    stored = {k for k, v in ConfigStore.instance().repo.items() if isinstance(v, dict)}
    return ({p.name for p in conf_dir().iterdir() if p.is_dir()} | stored) - {"hydra"}


def _check_group(group: str, names: list[Any], problems: list[VG3SError | str]) -> None:
    options = _group_options(group)
    kind = plugin_group(group)
    for name in map(str, names):
        if name in options:
            continue
        if kind is not None:  # a plugin: why it is missing (broken, ambiguous) or close matches
            known = plugin_problem(kind, name)
            try:
                if known:
                    raise PluginError(known)
                get_plugin(kind, name)
            except PluginError as e:
                problems.append(e)
                continue
        problems.append(f"{group}={name}: no such option{close_match(name, options)} "
                        f"(options: {', '.join(sorted(options))})")


def _raise(problems: list[VG3SError | str]) -> None:
    """One problem that is a vg3s error of its own is raised as itself; several become one ConfigError."""
    if len(problems) == 1 and isinstance(problems[0], VG3SError):
        raise problems[0]
    if problems:
        raise ConfigError([str(p) for p in problems], what="command line")


def _check_value(cfg: DictConfig, key: str, value: Any, problems: list[VG3SError | str]) -> bool:
    """Assign ``value`` to ``key`` of ``cfg`` (struct mode: unknown keys fail, types are checked)."""
    parent_key, _, leaf = key.rpartition(".")
    parent = OmegaConf.select(cfg, parent_key, throw_on_missing=False) if parent_key else cfg
    if not isinstance(parent, DictConfig) or leaf not in parent:
        where = parent_key or "the top level"
        options = list(parent) if isinstance(parent, DictConfig) else []
        kind = OmegaConf.get_type(parent).__name__ if isinstance(parent, DictConfig) else "-"
        guess = close_match(leaf, options).replace("did you mean ", f"did you mean {parent_key}." if parent_key else
                                                   "did you mean ")
        problems.append(f"{key}: no such setting in {where} ({kind}){guess}"
                        + (f" (settings: {', '.join(sorted(map(str, options)))})" if options else ""))
        return False
    try:
        OmegaConf.update(cfg, key, value, merge=True)
    except OmegaConfBaseException as e:
        problems.append(f"{key}={value!r}: {first_line(e)}")
        return False
    return True


_SEEDS = re.compile(r"\+{0,2}seeds=(.*)")
_MULTIRUN_FLAGS = ("-m", "--multirun")


def expand_seeds(argv: list[str]) -> list[str]:
    """``argv`` with the ``seeds=N`` shorthand replaced by ``seed=0,1,...,N-1`` (a sweep: ``--multirun``).

    Raises a :class:`~vg3s.errors.ConfigError` for a count that is not a whole number >= 1, for ``seeds=`` beside
    ``seed=``, and for ``seeds=N > 1`` without ``--multirun``.
    """
    found = [a for a in argv if _SEEDS.fullmatch(a)]
    if not found:
        return list(argv)
    problems = []
    if len(found) > 1:
        problems.append(f"{' '.join(found)}: give seeds=N once")
    raw = _SEEDS.fullmatch(found[-1]).group(1)  # type: ignore[union-attr]
    n = int(raw) if raw.strip().isdigit() else 0
    if n < 1:
        problems.append(f"{found[-1]}: seeds=N takes the number of seeds, a whole number >= 1 (seeds=3 runs "
                        "seed=0,1,2); for other seeds sweep seed itself: seed=3,4,5")
    seed_args = [a for a in argv if re.fullmatch(r"\+{0,2}seed=.*", a)]
    if seed_args:
        problems.append(f"{found[-1]} and {seed_args[0]}: give either seeds=N (seed=0..N-1) or seed=..., not both")
    if n > 1 and not any(a in _MULTIRUN_FLAGS for a in argv):
        problems.append(f"{found[-1]} runs {n} jobs (seed={','.join(map(str, range(n)))}), a sweep: add --multirun "
                        f"(python -m vg3s --multirun ... {found[-1]})")
    _raise(problems)
    seeds = f"seed={','.join(map(str, range(n)))}"
    return [seeds if a == found[-1] else a for a in argv if a not in found[:-1]]


def _primary_defaults() -> dict[str, str]:
    """``{group: option}`` of the defaults list of ``conf/config.yaml`` (the groups that have a default)."""
    cfg = OmegaConf.load(conf_dir() / "config.yaml")
    out = {}
    for d in cfg.get("defaults", []):
        if isinstance(d, DictConfig):
            out.update({str(k).removeprefix("override ").lstrip("/"): str(v) for k, v in d.items()})
    return out


def _choice_fix(line: str, plus: bool) -> str:
    """``line`` (a group override as typed) with one leading ``+`` (``plus``) or none."""
    bare = line.lstrip("+")
    return f"+{bare}" if plus else bare


def _needs_plus(group: str) -> bool:
    return group not in _primary_defaults()


def _unknown_group(o: Any, groups: set[str]) -> str:
    """The message for ``+name=value`` where ``name`` is no config group (and no setting)."""
    key = o.key_or_group
    value = o.input_line.split("=", 1)[1] if "=" in o.input_line else ""
    match = close_match(key, groups)
    guess = ""
    if match:
        group = match.removeprefix("; did you mean ").removesuffix("?")
        guess = f"; did you mean {'+' if _needs_plus(group) else ''}{group}={value}?"
    return f"{o.input_line}: no config group or setting named {key!r}{guess} (groups: {', '.join(sorted(groups))})"


def _others(group: str, lines: list[str]) -> str:
    """The other ``+group=`` choices of a command line that bring defaults lists of their own."""
    others = [line for line in lines if line.startswith("+") and not line.lstrip("+").startswith(f"{group}=")
              and line.lstrip("+").split("=")[0] in ("experiment", "pipeline")]
    return ", ".join(others)


def _compose_choices(group_overrides: list[tuple[Any, str]], problems: list[VG3SError | str]) -> DictConfig | None:
    """Hydra's composition of the group choices; each ``+`` Hydra refuses (a missing one, one too many) becomes a
    problem naming the fix, and the composition is retried with the fix, so every such mistake is reported."""
    lines = [line for _, line in group_overrides]
    by_key = {o.key_or_group: i for i, (o, _) in enumerate(group_overrides)}
    defaults = _primary_defaults()
    for _ in range(len(lines) + 1):
        try:
            return compose_raw(lines)
        except (HydraException, OmegaConfBaseException) as e:  # ConfigCompositionException and the like
            msg = str(e)
            missing = re.match(r"Could not override '([^']+)'", msg)
            twice = re.match(r"(\S+) appears more than once in the final defaults list", msg) or \
                re.match(r"Multiple values for (\S+)\.", msg)
            force = re.match(r"force-add of config groups is not supported: '([^']+)'", msg)
            key = (missing or twice).group(1) if (missing or twice) else None
            i = by_key.get(key) if key is not None else None
            if missing and i is not None:
                o = group_overrides[i][0]
                problems.append(f"{o.input_line}: {key} has no default to override, so choosing one takes a '+': "
                                f"{_choice_fix(o.input_line, True)}")
                lines[i] = _choice_fix(lines[i], True)
                continue
            if twice and i is not None and lines[i].startswith("+"):
                o = group_overrides[i][0]
                if key in defaults:
                    why = f"{key} has a default ({key}={defaults[key]})"
                else:
                    others = _others(key, lines)
                    why = f"{key} is already chosen by {others or 'another config of the command line'}"
                problems.append(f"{o.input_line}: {why}, which only an override without '+' replaces: "
                                f"{_choice_fix(o.input_line, False)}")
                lines[i] = _choice_fix(lines[i], False)
                continue
            if twice:
                problems.append(f"{key} is chosen twice, by {_others(key, lines) or 'the defaults lists'}; give one "
                                f"of them, or choose {key} without '+' ({key}=NAME) to override")
                return None
            if force:
                line = force.group(1)
                group = line.lstrip("+").split("=")[0]
                problems.append(f"{line}: '++' does not apply to a config group; choose it with "
                                f"{_choice_fix(line, _needs_plus(group))}")
                j = lines.index(line) if line in lines else None
                if j is None:
                    return None
                lines[j] = _choice_fix(line, _needs_plus(group))
                continue
            problems.append(first_line(e))
            return None
    return None


def check_command_line(argv: list[str]) -> None:
    """Raise one :class:`~vg3s.errors.ConfigError` listing every bad group choice, key and value of ``argv``.

    ``argv`` is what ``python -m vg3s`` receives (flags such as ``--multirun`` / ``--cfg job`` are skipped).
    Group choices are checked by name (plugins through the registry, with close matches; a single bad plugin
    raises its own :class:`~vg3s.errors.PluginError`) and composed with the first choice of each, a ``+`` that
    Hydra refuses (missing, or one too many) becoming a problem that names the fix; then every ``key=value`` is
    assigned to it in struct mode (unknown keys and values of the wrong type fail), each value of a sweep, and
    finally the value rules of every node are checked (:func:`validate`, with the first value of each sweep).
    Several values without ``--multirun`` are a problem once nothing else is. ``hydra.*`` keys are left to Hydra.
    """
    argv = expand_seeds(argv)
    args = get_args_parser().parse_args(argv)
    register_configs()  # the plugins' groups and options
    try:
        overrides = OverridesParser.create().parse_overrides(list(args.overrides))
    except HydraException as e:
        raise ConfigError(first_line(e), what="command line") from None
    groups = _groups()
    settings = root_settings()
    problems: list[VG3SError | str] = []
    sweeps: list[VG3SError | str] = []
    choices: list[tuple[Any, str]] = []
    values = []
    for o in overrides:
        key = o.key_or_group
        if key.split(".")[0] == "hydra" or key.startswith("hydra/"):
            continue
        if o.is_sweep_override() and not args.multirun:  # said when nothing else is wrong (its values are checked)
            sweeps.append(f"{o.input_line}: several values are a sweep, which runs with --multirun (python -m "
                          f"vg3s --multirun ...); quote the value for a string with commas: {key}='...'")
        if key not in groups:
            if "." not in key and "/" not in key and key not in settings and not o.is_delete():
                problems.append(_unknown_group(o, groups))
                continue
            values.append(o)
        elif o.is_delete():
            choices.append((o, f"~{key}"))
        elif _values(o):  # (a glob sweep of a group keeps its default here)
            before = len(problems)
            _check_group(key, _values(o), problems)
            name = str(_values(o)[0])
            if len(problems) > before:  # a bad name: compose with a known one, to find a misplaced '+' as well
                options = sorted(_group_options(key))
                name = next(iter(close_matches(name, options, n=1, cutoff=0)), name) if options else name
            choices.append((o, f"{'++' if o.is_force_add() else '+' if o.is_add() else ''}{key}={name}"))
    cfg = _compose_choices(choices, problems)
    if cfg is None:
        _raise(problems)  # a bad choice would only add noise below
        return
    if any(isinstance(p, VG3SError) for p in problems):
        _raise(problems)
    OmegaConf.set_struct(cfg, True)
    for o in values:
        key = o.key_or_group
        if o.is_delete():
            continue
        existing = OmegaConf.select(cfg, key, default=None)
        if o.is_add() and not o.is_force_add() and existing is not None:
            problems.append(f"{o.input_line}: {key} is a setting already ({key}={existing}), set without '+': "
                            f"{o.input_line.lstrip('+')}")
            continue
        if o.is_add() and existing is None:
            continue  # a new key: nothing to check it against
        group = key.split(".")[0]
        if group in groups and OmegaConf.select(cfg, group, default=None) is None:
            problems.append(f"{key}: no {group} is chosen, so it has no settings; choose one first "
                            f"({'+' if _needs_plus(group) else ''}{group}=NAME)")
            continue
        for v in _values(o)[::-1]:  # every value of a sweep; the first stays set for the value rules
            if not _check_value(cfg, key, _plain(v), problems):
                break
    problems.extend(validate(cfg))
    _raise(problems or sweeps)


def _plain(value: Any) -> Any:
    """Hydra's parsed override values as plain Python (their list / dict types are OmegaConf-compatible)."""
    if isinstance(value, (ListConfig, DictConfig)):
        return OmegaConf.to_container(value)
    return value
