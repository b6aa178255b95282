r'''Options declared once: a dataclass field carries its doc and how the command line shows it, and everything else
is derived from the fields -- the configurations' docstrings, the method constructors' signatures and docs, the
experiments' settings and ``train.py``'s flags and help.

.. code-block:: python

    @documented
    @dataclass(frozen=True)
    class MyConfig:
        """What it configures."""
        n_envs: int = option(200, "trajectories per generator step", cli="reconstruction", flag="--N", minimum=1)

* :func:`option` -- a field with its doc (and, with ``cli=GROUP``, a flag in that group of ``train.py``);
* :func:`derive` -- the same option in another dataclass (an experiment's settings) with its own default;
* :func:`documented` -- appends ``:param name: doc`` for every field to a class's docstring;
* :class:`Options` -- a constructor's keyword options gathered from configuration classes: its signature, its
  docs, and the values a call gave, checked by name;
* :func:`add_flags` -- one ``argparse`` flag per field of a settings class that has a ``cli`` group.
* :func:`load_callable` -- the callable an option names as ``MODULE:NAME`` (a transition, a reward, an action map).

This module imports only the standard library.
'''

from __future__ import annotations

import argparse
import dataclasses
import difflib
import importlib
import importlib.util
import inspect
import os
import re
import sys
from collections.abc import Callable, Iterable, Mapping
from typing import Any

_MISSING = dataclasses.MISSING
_KEYS = ("doc", "cli", "flag", "const", "minimum", "choices", "name", "section")


def option(default: Any = _MISSING, doc: str = "", *, factory: Callable[[], Any] | None = None, cli: str | None = None,
           flag: str | None = None, const: Any = None, minimum: float | None = None,
           choices: Iterable[str] | None = None, name: str | None = None, section: str | None = None) -> Any:
    """A dataclass field that declares one option.

    :param default: its default (``factory`` for a mutable one)
    :param doc: what it does, in reST (the command line shows it without markup)
    :param cli: the group of ``train.py``'s help that shows it as a flag (``None``: no flag)
    :param flag: the flag (default ``--`` and the name with dashes; ``--no-NAME`` for an option that is on by
        default)
    :param const: the flag takes no value and sets the option to this
    :param minimum: the smallest value the flag accepts
    :param choices: the values the flag accepts
    :param name: the option's name outside its configuration (an experiment's settings, the command line), where it
        differs from the field's (the discriminator's ``all_rollouts`` is ``disc_all_rollouts`` there)
    :param section: the table of a configuration file that holds it (``train.py fit --config``)
    """
    metadata = {"doc": doc, "cli": cli, "flag": flag, "const": const, "minimum": minimum,
                "choices": tuple(choices) if choices is not None else None, "name": name,
                "section": section}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def check_choices(config: Any, *names: str) -> None:
    """Refuse a value of a configuration's option outside the ``choices`` it declares, naming the option, the
    choices and the value: every such option of ``config`` (a dataclass instance), or those ``names``.

    :raises ValueError: ``"<name>: expected one of (...), found <value>"``
    """
    for f in dataclasses.fields(config):
        choices = f.metadata.get("choices")
        if choices and (not names or f.name in names) and getattr(config, f.name) not in choices:
            raise ValueError(f"{f.name}: expected one of {choices}, found {getattr(config, f.name)!r}")


def field_of(cls: type, name: str) -> dataclasses.Field:
    """The field ``name`` of dataclass ``cls``."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise KeyError(f"{cls.__name__} has no field {name!r}")


def default_of(f: dataclasses.Field) -> Any:
    """A field's default value (a fresh one for a ``default_factory``)."""
    if f.default_factory is not _MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None if f.default is _MISSING else f.default


def public_name(f: dataclasses.Field) -> str:
    """The option's name outside its configuration (:func:`option`'s ``name``, else the field's)."""
    return f.metadata.get("name") or f.name


def derive(cls: type, name: str, default: Any = _MISSING, **changes: Any) -> Any:
    """Field ``name`` of ``cls`` declared again elsewhere (an experiment's settings): the same doc, and its own
    ``default`` and flag settings (``changes``: :func:`option`'s keywords)."""
    f = field_of(cls, name)
    meta = {k: f.metadata.get(k) for k in _KEYS}
    meta.update(changes)
    if default is _MISSING:
        default = default_of(f)
    if isinstance(default, dict | list):
        value = default
        return option(doc=meta.pop("doc"), factory=lambda: type(value)(value), **meta)
    return option(default, meta.pop("doc"), **meta)


def documented(cls: type) -> type:
    """Append ``:param name: doc`` for every documented field to a dataclass's docstring."""
    lines = [param_line(f.name, f.metadata["doc"]) for f in dataclasses.fields(cls) if f.metadata.get("doc")]
    cls.__doc__ = inspect.cleandoc(cls.__doc__ or "") + "\n\n" + "\n".join(lines)
    return cls


def param_line(name: str, doc: str) -> str:
    """``:param name: doc``, wrapped at 120 characters with a hanging indent."""
    words, lines, line = doc.split(), [], f":param {name}:"
    for word in words:
        if len(line) + 1 + len(word) > 116:
            lines.append(line)
            line = "    " + word
        else:
            line += " " + word
    return "\n".join([*lines, line])


def plain(doc: str) -> str:
    """A reST doc without markup, for the command line: ````x```` -> ``x``, ``:class:`~a.b.C``` -> ``C``."""
    doc = re.sub(r":\w+:`~?([^`]*)`", lambda m: m.group(1).rsplit(".", 1)[-1] if "~" in m.group(0) else m.group(1),
                 doc)
    return " ".join(doc.replace("``", "").split())


def cli_help(doc: str) -> str:
    """:func:`plain`, with ``%`` escaped for ``argparse``."""
    return plain(doc).replace("%", "%%")


class Options:
    """The keyword options of a method's constructor, gathered from the fields of configuration classes.

    :param sources: the dataclasses whose fields are options, in the order the signature shows them
    :param exclude: field names that are not options of this constructor
    :param defaults: ``name -> (default, note)``: a constructor default that differs from the field's, and the doc
        sentence that says what it means
    """

    def __init__(self, *sources: type, exclude: Iterable[str] = (), defaults: Mapping[str, tuple[Any, str]] | None = None
                 ) -> None:
        defaults = dict(defaults or {})
        self.fields: dict[str, tuple[type, dataclasses.Field]] = {}
        self.defaults: dict[str, Any] = {}
        self.docs: dict[str, str] = {}
        for source in sources:
            for f in dataclasses.fields(source):
                if f.name in exclude or f.name in self.fields:
                    continue
                self.fields[f.name] = (source, f)
                value, note = defaults.pop(f.name, (_MISSING, ""))
                self.defaults[f.name] = default_of(f) if value is _MISSING else value
                self.docs[f.name] = (f.metadata.get("doc", "") + (f" ({note})" if note else "")).strip()
        if defaults:
            raise KeyError(f"defaults for unknown options {sorted(defaults)}")

    def without(self, *names: str) -> Options:
        """These options less ``names`` (a subclass that fixes them)."""
        out = Options.__new__(Options)
        out.fields = {k: v for k, v in self.fields.items() if k not in names}
        out.defaults = {k: v for k, v in self.defaults.items() if k not in names}
        out.docs = {k: v for k, v in self.docs.items() if k not in names}
        return out

    def resolve(self, who: str, given: Mapping[str, Any]) -> dict[str, Any]:
        """Every option's value: ``given`` over the defaults; an unknown name is a ``TypeError`` naming it."""
        unknown = [k for k in given if k not in self.fields]
        if unknown:
            hints = [f"{k!r} (did you mean {close[0]!r}?)" if (close := difflib.get_close_matches(k, self.fields, 1))
                     else repr(k) for k in unknown]
            raise TypeError(f"{who}: unexpected argument(s) {', '.join(hints)}; its options are "
                            f"{', '.join(self.fields)}")
        return {**self.defaults, **given}

    @staticmethod
    def of(cls: type, values: Mapping[str, Any]) -> dict[str, Any]:
        """The values that are fields of ``cls``."""
        names = {f.name for f in dataclasses.fields(cls)}
        return {k: v for k, v in values.items() if k in names}

    def signature(self, leading: Iterable[inspect.Parameter] = ()) -> inspect.Signature:
        """``(self, *leading, *, option=default, ...)``, the options keyword-only with their annotations."""
        params = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD), *leading]
        params += [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=self.defaults[name],
                                     annotation=f.type) for name, (_, f) in self.fields.items()]
        return inspect.Signature(params)

    def doc(self) -> str:
        """``:param name: doc`` for every option."""
        return "\n".join(param_line(name, doc) for name, doc in self.docs.items())


def constructor(cls: type, options: Options, leading: Iterable[str] = ("data", "transition"),
                extra: Mapping[str, str] | None = None) -> type:
    """Give ``cls.__init__`` (which takes ``*leading, **options``) the signature and the ``:param`` docs of
    ``options`` (and of ``extra``: keyword ``name -> doc`` added by a decorator, such as ``recipe``)."""
    leading_params = [inspect.Parameter(n, inspect.Parameter.POSITIONAL_OR_KEYWORD) for n in leading]
    sig = options.signature(leading_params)
    extra = dict(extra or {})
    sig = sig.replace(parameters=[*sig.parameters.values(),
                                  *(inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=None) for n in extra)])
    cls.__init__.__signature__ = sig  # type: ignore[misc]
    body = inspect.cleandoc(cls.__doc__ or "")
    cls.__doc__ = body + "\n\n" + options.doc() + "".join("\n" + param_line(n, d) for n, d in extra.items())
    cls.options = options  # type: ignore[attr-defined]
    return cls


# ---------------------------------------------------------------------------------------------- command line
def integer(low: float | None) -> Callable[[str], int]:
    """An ``argparse`` type: an integer ``>= low``."""
    return _bounded(int, "an integer", low)


def number(low: float | None) -> Callable[[str], float]:
    """An ``argparse`` type: a number ``>= low``."""
    return _bounded(float, "a number", low)


def _bounded(convert: Callable[[str], Any], what: str, low: float | None) -> Callable[[str], Any]:
    expected = what + ("" if low is None else f" >= {low:g}")

    def parse(text: str) -> Any:
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, found {text!r}") from None
        if low is not None and not value >= low:
            raise argparse.ArgumentTypeError(f"expected {expected}, found {text}")
        return value

    return parse


def _choice(choices: Iterable[str]) -> Callable[[str], str]:
    """An ``argparse`` type: one of ``choices``, in any case (``ppo`` -> ``PPO``)."""
    by_lower = {c.lower(): c for c in choices}

    def parse(text: str) -> str:
        return by_lower.get(text.lower(), text)  # argparse reports a value not among the choices

    return parse


def add_flags(parser: argparse.ArgumentParser, cls: type, groups: dict[str, Any] | None = None,
              skip: Iterable[str] = ()) -> list[str]:
    """One flag per field of dataclass ``cls`` with a ``cli`` group, its help the field's doc; every flag defaults to
    ``None`` (unset: the preset's value).  ``groups`` holds the argument groups made so far (shared between calls);
    returns the names of the fields given flags."""
    groups = {} if groups is None else groups
    names = []
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if not meta.get("cli") or f.name in skip:
            continue
        if meta["cli"] not in groups:
            groups[meta["cli"]] = parser.add_argument_group(meta["cli"])
        _add_flag(groups[meta["cli"]], f)
        names.append(f.name)
    return names


def _add_flag(group: Any, f: dataclasses.Field) -> None:
    meta, default = f.metadata, default_of(f)
    kind = str(f.type).replace(" | None", "").replace("Optional[", "").strip()
    name = public_name(f)
    help_ = cli_help(meta["doc"])
    kwargs: dict[str, Any] = {"dest": f.name, "default": None}
    if meta.get("const") is not None or kind == "bool":
        const = meta["const"] if meta.get("const") is not None else not default
        flag = meta.get("flag") or ("--no-" if const is False else "--") + name.replace("_", "-")
        if const is False:
            help_ = "off: " + help_
        elif const is not True:
            help_ = f"{name} = {const}: " + help_
        group.add_argument(flag, action="store_const", const=const, help=help_, **kwargs)
        return
    flag = meta.get("flag") or "--" + name.replace("_", "-")
    inner = kind
    if kind.startswith(("tuple[", "list[")):
        inner = kind[kind.index("[") + 1:].split(",")[0].rstrip("]").strip()
        kwargs["nargs"] = "+"
    low = meta.get("minimum")
    kwargs["type"] = integer(low) if inner == "int" else number(low) if inner == "float" else str
    if meta.get("choices"):
        kwargs["choices"] = meta["choices"]
        kwargs["type"] = _choice(meta["choices"])
    shown = default if not isinstance(default, tuple) else " ".join(map(str, default))
    if default not in (None, "", (), [], {}):
        help_ += f" (default {shown})"
    group.add_argument(flag, help=help_, **kwargs)


def load_callable(spec: str, what: str) -> Any:
    """``MODULE:NAME`` (an importable module or a ``.py`` file path) -> the callable, or a ``ValueError`` naming the
    module or the callable.  A file runs once, as an imported module does, and again only when it has changed."""
    module_name, sep, name = spec.rpartition(":")
    if not sep or not module_name or not name:
        raise ValueError(f"{what}: expected MODULE:NAME (a module path or a .py file, a colon, a callable's name), "
                         f"found {spec!r}")
    try:
        if module_name.endswith(".py"):
            if not os.path.exists(module_name):
                raise ValueError(f"{what}: no such file {module_name!r}")
            unique = f"_sb3_demer_user_{abs(hash(os.path.abspath(module_name)))}"
            stamp = os.stat(module_name).st_mtime_ns
            module = sys.modules.get(unique)
            if getattr(module, "__sb3_demer_stamp__", None) != stamp:  # run once per version of the file, as import
                module_spec = importlib.util.spec_from_file_location(unique, module_name)
                module = importlib.util.module_from_spec(module_spec)  # type: ignore[arg-type]
                sys.modules[unique] = module
                module_spec.loader.exec_module(module)  # type: ignore[union-attr]
                module.__sb3_demer_stamp__ = stamp  # type: ignore[attr-defined]
        else:  # as a command-line tool would: modules of the current folder are importable
            if os.getcwd() not in sys.path:
                sys.path.insert(0, os.getcwd())
            module = importlib.import_module(module_name)
    except ValueError:
        raise
    except Exception as err:  # noqa: BLE001 - any failure to import the user's module is theirs to fix
        raise ValueError(f"{what}: cannot import module {module_name!r} ({type(err).__name__}: {err})") from None
    if not hasattr(module, name):
        raise ValueError(f"{what}: module {module_name!r} has no callable {name!r}")
    fn = getattr(module, name)
    if not callable(fn):
        raise ValueError(f"{what}: {module_name}:{name} is not callable (found {type(fn).__name__})")
    return fn


__all__ = ["Options", "add_flags", "constructor", "default_of", "derive", "documented", "field_of", "integer",
           "load_callable", "number", "option", "param_line", "plain", "public_name"]
