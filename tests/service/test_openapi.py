"""OpenAPI is complete: every operation has a summary and a description, every parameter and every
field of every schema has a description, and request bodies carry examples."""

from __future__ import annotations

from typing import Any

from service.app import create_app
from service.settings import Settings

FOREIGN_PREFIXES = ("/dashboard",)  # the dashboard's module documents itself
FOREIGN_SCHEMAS = ("HTTPValidationError", "ValidationError")


def openapi(tmp_path) -> dict[str, Any]:  # noqa: ANN001
    return create_app(Settings(data_dir=tmp_path)).openapi()


def test_every_operation_and_parameter_is_described(tmp_path) -> None:  # noqa: ANN001
    spec = openapi(tmp_path)
    missing = []
    for path, item in spec["paths"].items():
        if path.startswith(FOREIGN_PREFIXES):
            continue
        for method, op in item.items():
            where = f"{method.upper()} {path}"
            if not op.get("summary") or not op.get("description"):
                missing.append(f"{where}: summary/description")
            for p in op.get("parameters", []):
                if not p.get("description"):
                    missing.append(f"{where}: parameter {p['name']}")
            for status, resp in op["responses"].items():
                if not resp.get("description"):
                    missing.append(f"{where}: response {status}")
    assert not missing, missing


def refs(node: Any) -> set[str]:
    if isinstance(node, dict):
        out = {node["$ref"].rsplit("/", 1)[1]} if isinstance(node.get("$ref"), str) else set()
        return out.union(*(refs(v) for v in node.values()))
    if isinstance(node, list):
        return set().union(*(refs(v) for v in node))
    return set()


def test_every_schema_field_is_described(tmp_path) -> None:  # noqa: ANN001
    spec = openapi(tmp_path)
    schemas = spec["components"]["schemas"]
    ours = refs([item for path, item in spec["paths"].items() if not path.startswith(FOREIGN_PREFIXES)])
    todo = list(ours)
    while todo:  # every schema our operations reach
        for name in refs(schemas[todo.pop()]) - ours:
            ours.add(name)
            todo.append(name)
    missing = []
    for name in sorted(ours - set(FOREIGN_SCHEMAS)):
        for field, prop in schemas[name].get("properties", {}).items():
            if not prop.get("description"):
                missing.append(f"{name}.{field}")
    assert len(ours) > 20
    assert not missing, missing


def test_request_bodies_have_examples(tmp_path) -> None:  # noqa: ANN001
    spec = openapi(tmp_path)
    for name in ("LearnRequest", "ActRequest", "AliasRequest", "EvaluateRequest"):
        props = spec["components"]["schemas"][name]["properties"]
        for field, prop in props.items():
            assert prop.get("examples"), f"{name}.{field}"
