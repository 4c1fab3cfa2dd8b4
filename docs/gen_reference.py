"""Pages written at build time (mkdocs-gen-files): the home page from the README, the CLI from
the typer app, the HTTP API from the service's OpenAPI document, the metrics from the
service's registry, the settings from the pydantic model. Each fact keeps its one home in the
code; these pages only read it."""

from __future__ import annotations

import json
from pathlib import Path
from types import UnionType
from typing import Literal, Union, get_args, get_origin

import mkdocs_gen_files
from prometheus_client import CollectorRegistry

from uaq_monitor import Guard
from uaq_monitor.cli import click_command
from uaq_monitor.serve.app import create_app
from uaq_monitor.serve.metrics import Metrics
from uaq_monitor.serve.settings import Settings

RESULTS = Path(__file__).parent / "results"
TYPES = {"counter": "counter", "gauge": "gauge", "histogram": "histogram", "info": "info"}


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def http_page() -> None:
    doc = create_app(Settings()).openapi()
    with mkdocs_gen_files.open("reference/openapi.json", "w") as f:
        json.dump(doc, f, indent=2)
    lines = [
        "# HTTP API",
        "",
        f"The service's OpenAPI document ({doc['info']['title']} {doc['info']['version']}), "
        "read from the app at build time: [openapi.json](openapi.json). A running server "
        "serves the same document at `/openapi.json` and its Swagger UI at `/docs`.",
        "",
        "| method | path | summary | request body | responses |",
        "|---|---|---|---|---|",
    ]
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            body = op.get("requestBody", {}).get("content", {})
            schemas = [
                c.get("schema", {}).get("$ref", "").rsplit("/", 1)[-1] or mime
                for mime, c in body.items()
            ]
            codes = ", ".join(sorted(op.get("responses", {})))
            summary = op.get("summary") or op.get("description", "").split("\n")[0]
            lines.append(
                f"| {method.upper()} | `{path}` | {_cell(summary)} | "
                f"{_cell(', '.join(schemas)) or '-'} | {codes} |"
            )
    lines += ["", "## Schemas", ""]
    for name, schema in doc.get("components", {}).get("schemas", {}).items():
        lines += [f"### {name}", ""]
        if schema.get("description"):
            lines += [_cell(schema["description"]), ""]
        props = schema.get("properties", {})
        if props:
            required = set(schema.get("required", []))
            lines += ["| field | type | required | description |", "|---|---|---|---|"]
            for field, spec in props.items():
                kind = spec.get("type") or spec.get("$ref", "").rsplit("/", 1)[-1]
                if not kind and "anyOf" in spec:
                    kind = " or ".join(
                        a.get("type") or a.get("$ref", "").rsplit("/", 1)[-1] for a in spec["anyOf"]
                    )
                lines.append(
                    f"| `{field}` | {_cell(kind or 'any')} | "
                    f"{'yes' if field in required else ''} | {_cell(spec.get('description', ''))} |"
                )
            lines.append("")
    with mkdocs_gen_files.open("reference/http.md", "w") as f:
        f.write("\n".join(lines) + "\n")


def metrics_page() -> None:
    metrics = Metrics.for_guard(
        Guard.load("cartpole-energy-dqn", fallback_action=0), CollectorRegistry()
    )
    lines = [
        "# Metrics",
        "",
        "Every series the service exposes on `GET /metrics` (and `Metrics.for_guard(guard)` "
        "in-process), read from its registry at build time. No `_created` series.",
        "",
        "| metric | type | labels | what |",
        "|---|---|---|---|",
    ]
    for family in metrics.registry.collect():
        name = family.name + ("_total" if family.type == "counter" else "")
        labels = sorted(
            {k for s in family.samples for k in s.labels if k not in ("le", "quantile")}
        )
        labels = labels or _declared_labels(metrics, family.name)
        lines.append(
            f"| `{name}` | {TYPES.get(family.type, family.type)} | "
            f"{', '.join(f'`{k}`' for k in labels) or '-'} | {_cell(family.documentation)} |"
        )
    with mkdocs_gen_files.open("reference/metrics.md", "w") as f:
        f.write("\n".join(lines) + "\n")


def _declared_labels(metrics: Metrics, name: str) -> list[str]:
    """Label names of a metric with no samples yet (a labelled counter never incremented)."""
    for value in vars(metrics).values():
        if getattr(value, "_name", None) == name:
            return list(getattr(value, "_labelnames", ()))
    return []


def _type_name(annotation) -> str:
    """``int``, ``path or none``, ``fallback / abstain / report`` (a Literal's values)."""
    if get_origin(annotation) is Literal:
        return " / ".join(f"`{a}`" for a in get_args(annotation))
    if get_origin(annotation) in (Union, UnionType):
        return " or ".join(_type_name(a) for a in get_args(annotation))
    if annotation is type(None):
        return "none"
    return getattr(annotation, "__name__", str(annotation)).lower()


def settings_page() -> None:
    lines = [
        "# Settings",
        "",
        "`uaq serve` reads its settings from `UAQ_*` environment variables (its flags, "
        "where it has one, win), read from `uaq_monitor.serve.settings.Settings` at build time.",
        "",
        "| variable | type | default | what |",
        "|---|---|---|---|",
    ]
    prefix = Settings.model_config.get("env_prefix", "")
    for field, info in Settings.model_fields.items():
        kind = _type_name(info.annotation)
        default = "-" if info.default is None else f"`{info.default}`"
        lines.append(
            f"| `{(prefix + field).upper()}` | {_cell(kind)} | {default} | "
            f"{_cell(info.description or '')} |"
        )
    with mkdocs_gen_files.open("reference/settings.md", "w") as f:
        f.write("\n".join(lines) + "\n")


def figure1_page() -> None:
    """The chain world's Figure 1: its picture and the numbers its script wrote beside it."""
    numbers = json.loads((RESULTS / "figure1-chain.json").read_text())
    lines = [
        "# Figure 1: the chain world",
        "",
        "Written by `python benchmarks/figure1_chain.py "
        f"--seed {numbers['seed']} --steps {numbers['steps']}` "
        "(`docs/results/figure1-chain.png` and `.json`).",
        "",
        "![Q-values and energy over chain positions](figure1-chain.png)",
        "",
        "| quantity | value |",
        "|---|---|",
    ]
    lines += [
        f"| `{k}` | {v:.4g} |" if isinstance(v, float) else f"| `{k}` | {v} |"
        for k, v in numbers.items()
        if not isinstance(v, (list, dict))
    ]
    with mkdocs_gen_files.open("results/figure1-chain.md", "w") as f:
        f.write("\n".join(lines) + "\n")


def cli_page() -> None:
    """Every command of ``uaq`` with its arguments and options, from the typer app itself
    (the same records ``uaq COMMAND --help`` prints)."""
    root = click_command
    lines = [
        "# CLI",
        "",
        "Every `uaq` command with its arguments and options, read from the command line's "
        "own definition at build time (`uaq COMMAND --help` prints the same).",
        "",
    ]

    def walk(command, path: list[str], parent) -> None:
        ctx = command.context_class(command, info_name=path[-1], parent=parent)
        if path != ["uaq"]:
            lines.extend([f"## `{' '.join(path)}`", ""])
        lines.extend([(command.help or "").strip(), ""])
        pieces = " ".join(command.collect_usage_pieces(ctx))
        lines.extend(["```text", f"{' '.join(path)} {pieces}", "```", ""])
        rows = []
        for param in command.get_params(ctx):
            if param.hidden if hasattr(param, "hidden") else False:
                continue
            if param.param_type_name == "argument":
                rows.append((f"`{param.name.upper()}`", _cell(getattr(param, "help", "") or "")))
                continue
            record = param.get_help_record(ctx)
            if record:
                rows.append((f"`{record[0]}`", _cell(record[1])))
        if rows:
            lines.extend(["| argument / option | what |", "|---|---|"])
            lines.extend(f"| {a} | {b} |" for a, b in rows)
            lines.append("")
        for name in sorted(getattr(command, "commands", {})):
            walk(command.commands[name], [*path, name], ctx)

    walk(root, ["uaq"], None)
    with mkdocs_gen_files.open("reference/cli.md", "w") as f:
        f.write("\n".join(lines) + "\n")


def home_page() -> None:
    """The site's home is the README, its links made relative to the docs folder."""
    readme = (RESULTS.parents[1] / "README.md").read_text()
    with mkdocs_gen_files.open("index.md", "w") as f:
        f.write(readme.replace("](docs/", "]("))


home_page()
cli_page()
http_page()
metrics_page()
settings_page()
figure1_page()
