"""The package root's stub (api/chatterfree/__init__.pyi) names what __init__.py serves."""

from __future__ import annotations

import ast
from pathlib import Path

import chatterfree

STUB = Path(__file__).resolve().parents[2] / "api" / "chatterfree" / "__init__.pyi"


def test_the_stub_declares_every_name_of_the_root_and_no_other():
    tree = ast.parse(STUB.read_text())
    declared = {alias.name for node in tree.body if isinstance(node, ast.ImportFrom) for alias in node.names}
    declared |= {node.target.id for node in tree.body if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)}
    stub_all = next(ast.literal_eval(node.value) for node in tree.body
                    if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets))
    assert stub_all == chatterfree.__all__
    assert declared == set(chatterfree.__all__)
    for name in chatterfree.__all__:  # and each is what the root serves at run time
        assert getattr(chatterfree, name) is not None
    from chatterfree import api

    assert all(getattr(chatterfree, n) is getattr(api, n) for n in chatterfree.__all__ if n != "__version__")
