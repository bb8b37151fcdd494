"""MkDocs hook: the config reference, rendered from td3walker/config.py at build time.

A page that holds the line ``<!-- config-reference -->`` gets, in its place, a table per
section of TD3Config: every key with its type, default, value in the default preset, the
rules validate() applies and its line of DESCRIPTIONS. Nothing is typed by hand, so the page cannot drift from the code.
"""

from __future__ import annotations

import dataclasses

from td3walker.config import DEFAULT_PRESET, DESCRIPTIONS, REMOVED_KEYS, TD3Config, validation_rules

MARKER = "<!-- config-reference -->"
TYPE_RULES = {"bool": "true or false", "str": "a string"}  # what _coerce accepts, for keys with no range
FINITE = "a finite number"  # validate()'s rule for every float, said only where no other rule is


def _cell(text: str) -> str:
    """Text safe inside a Markdown table cell."""
    return text.replace("|", "\\|")


def _literal(value) -> str:
    """A default as it is written in a TOML file."""
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, int):
        return f"`{value:_}`" if abs(value) >= 10_000 else f"`{value}`"
    return f"`{value!r}`"


def render() -> str:
    """The reference as Markdown: a heading and a table per section."""
    defaults, preset, rules = TD3Config(), TD3Config.preset(DEFAULT_PRESET), validation_rules()
    parts = []
    for section in dataclasses.fields(TD3Config):
        table, preset_table = getattr(defaults, section.name), getattr(preset, section.name)
        parts += [f"## `[{section.name}]`", "",
                  f"| key | type | default | `{DEFAULT_PRESET}` | allowed | what it does |",
                  "|---|---|---|---|---|---|"]
        for field in dataclasses.fields(table):
            key = f"{section.name}.{field.name}"
            type_name = field.type if isinstance(field.type, str) else field.type.__name__
            own = [rule for rule in rules.get(key, []) if rule != FINITE] or rules.get(key, [])
            allowed = "; ".join(own) or TYPE_RULES.get(type_name, "any")
            default, in_preset = getattr(table, field.name), getattr(preset_table, field.name)
            shown = _literal(in_preset) if in_preset != default else "same"
            parts.append(f"| `{key}` | {type_name} | {_literal(default)} | {shown} | {_cell(allowed)} "
                         f"| {_cell(DESCRIPTIONS[key])} |")
        parts.append("")
    parts += ["## Removed keys", "",
              "Switches measured no better and removed ([What we tried](tried.md)): a file that sets one to "
              "its old value still loads, any other value is refused.", "", "| key | the only value accepted |",
              "|---|---|"]
    parts += [f"| `{key}` | {_literal(value)} |" for key, value in REMOVED_KEYS.items()]
    return "\n".join(parts) + "\n"


def on_page_markdown(markdown: str, page, config, files) -> str:
    """Replace the marker with the generated reference."""
    return markdown.replace(MARKER, render()) if MARKER in markdown else markdown
