"""Typer options derived from a config dataclass: one declaration per setting (as LeRobot derives lerobot-train's
options from its configs and CleanRL from its `Args`).

Each field becomes `--field-name`: its type from the annotation, its help from the field's doc string (the string
literal under it, as draccus reads them), its default shown from the dataclass. The option's own default is None
("not given"), so a command hands the config only what the user typed and a preset or the dataclass fills the rest;
a bool becomes `--x/--no-x`, a tuple a repeatable option named in the singular (`datasets` -> `--dataset DIR`, given
once per item). Checks stay in the config's `__post_init__`: an option adds none of its own.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from typing import Any, Callable, Optional

import typer
from typer.core import TyperGroup


def field_docs(cls: type) -> dict[str, str]:
    """Field name -> its doc string, one line, for `cls` and its dataclass bases."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass) or klass.__module__ == "builtins":
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for node, after in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                    and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def option_name(field: str, repeatable: bool = False) -> str:
    """The option of a field: --field-name, in the singular for a repeatable one."""
    name = field[:-1] if repeatable and field.endswith("s") else field
    return "--" + name.replace("_", "-")


def _cli_type(hint) -> type:
    """The type typer parses a field of annotation `hint` as (an optional's inner type; a tuple's items, repeatable)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if typing.get_origin(hint) is tuple:
        return list[str]
    return hint


def shown(value: Any) -> str:
    """A default as the help shows it."""
    if isinstance(value, tuple):
        return ",".join(map(str, value)) or "none"
    return "none" if value is None else str(value)


@dataclasses.dataclass(frozen=True)
class Options:
    """The options of one config dataclass: which fields, and how a typed value becomes the field's."""

    config: type
    """The config dataclass the options are derived from."""
    skip: tuple[str, ...] = ()
    """Fields that are not options (set by the command itself: the output of sys.argv, the subcommand's kind)."""
    parse: dict[str, Callable[[Any], Any]] = dataclasses.field(default_factory=dict)
    """Field -> how the typed value (a list of strings for a repeatable one) becomes the field's value (e.g. DIR:WEIGHT
    pairs); default: as typed, a repeatable one as a tuple."""
    defaults: dict[str, str] = dataclasses.field(default_factory=dict)
    """Field -> the default the help shows, where the dataclass's is not the whole story (a preset's, a derived one)."""
    label: str = ""
    """What picks this config in a command of several (e.g. `--kind video`): named where its default differs."""

    def fields(self) -> list[dataclasses.Field]:
        return [f for f in dataclasses.fields(self.config) if f.init and f.name not in self.skip]

    def parameters(self) -> list[inspect.Parameter]:
        """One keyword parameter per field, with its typer.Option."""
        hints, docs, params = typing.get_type_hints(self.config), field_docs(self.config), []
        for f in self.fields():
            doc, default = docs.get(f.name, ""), f.default  # MISSING where required or made by a factory: none shown
            required = default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            cli = _cli_type(hints[f.name])
            if f.name in self.defaults:
                doc += f" (default: {self.defaults[f.name]})"
            elif default is not dataclasses.MISSING:
                doc += f" (default: {('on' if default else 'off') if isinstance(default, bool) else shown(default)})"
            names = [f"{option_name(f.name)}/--no-{f.name.replace('_', '-')}"] if cli is bool else [self.option(f.name)]
            option = typer.Option(... if required else None, *names, help=doc)
            params.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=option,
                                            annotation=cli if required else Optional[cli]))
        return params

    def option(self, name: str) -> str:
        """The option of field `name`, as typed."""
        hint = _cli_type(typing.get_type_hints(self.config)[name])
        return option_name(name, repeatable=typing.get_origin(hint) is list)

    def given(self, values: dict[str, Any]) -> dict[str, Any]:
        """The config's keyword arguments for the options the user gave (None: not given)."""
        out = {}
        for f in self.fields():
            value = values.get(f.name)
            if value is None or (isinstance(value, list) and not value):  # not given (typer gives a repeatable [] then)
                continue
            if f.name in self.parse:
                value = self.parse[f.name](value)
            elif isinstance(value, list):
                value = tuple(value)
            out[f.name] = value
        return out


def command(body: Callable[..., None], *options: Options, extra: list[inspect.Parameter] = ()) -> Callable[..., None]:
    """A typer command whose options are the union of `options`' fields (one per name, the first config's help, with
    the others' defaults where they differ) and `extra`'s; it calls body(**values) with every option by name."""
    params: dict[str, inspect.Parameter] = {}
    for opts in options:
        for p in opts.parameters():
            if p.name not in params:
                params[p.name] = p
                continue
            first, mine = _default_of(options[0], p.name), _default_of(opts, p.name)
            if mine is not dataclasses.MISSING and mine != first:
                params[p.name].default.help = params[p.name].default.help.rstrip(")") + f"; {opts.label}: {shown(mine)})"
    for p in extra:
        params.setdefault(p.name, p)

    def run(**values):
        return body(**values)

    run.__signature__ = inspect.Signature(list(params.values()))
    run.__annotations__ = {p.name: p.annotation for p in params.values()}
    run.__doc__ = body.__doc__
    return run


def _default_of(opts: Options, name: str) -> Any:
    field = next((f for f in opts.fields() if f.name == name), None)
    return dataclasses.MISSING if field is None else field.default


class LazyGroup(TyperGroup):
    """A command group whose commands are built when one is asked for (click's lazy loading of subcommands): their
    options come from config classes whose modules import torch, which every other command would otherwise wait for.
    Fill `makers` (name -> (help, a function that returns the command's function)) on a subclass."""

    makers: dict[str, tuple[str, Callable[[], Callable]]] = {}

    def list_commands(self, ctx) -> list[str]:
        return [*super().list_commands(ctx), *self.makers]

    def get_command(self, ctx, name: str):
        if name not in self.makers:
            return super().get_command(ctx, name)
        help, make = self.makers[name]
        one = typer.Typer(add_completion=False)
        one.command(name, help=help)(make())
        return typer.main.get_command(one)  # an app of one command is that command
