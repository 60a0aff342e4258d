"""Compose separately exported ONNX graphs into one graph that runs only the part asked for.

ONNX Runtime evaluates every node of a graph on every call, whatever outputs are requested;
a file holding the range model, the proposer and the patch network side by side therefore
pays for all three on each call (measured: the patch network's call 0.63 ms as part of such a
graph, 0.28 ms alone). Here each part becomes a branch of ``If`` nodes selected by an int64
scalar input ``part`` (0, 1, 2, ...): only the chosen branch runs. Every branch returns all
outputs of all parts (the others as empty tensors: a part's fixed dimensions kept, its named
ones 0), as ``If`` requires. No input has a default value (an initializer of the same name):
onnxruntime-node and -web treat such inputs as constants and ignore what is fed to them. The
caller feeds every input, those of the parts it does not run as the tiny "idle" tensors the
model file's metadata lists (``io.idle_inputs``); an idle part never runs, so they cost
nothing. ``part`` is range-checked in the graph: a value outside ``0 .. n-1`` fails the call
(node ``part_check``) instead of silently running the last part.
"""
from __future__ import annotations

import numpy as np

from markerdepth.contract import PART_INPUT  # the composed graph's part selector


def _dims(value_info) -> list:
    return list(value_info.type.tensor_type.shape.dim)


def _empty_shape(vi) -> list[int]:
    """The shape of an output's empty stand-in: fixed dimensions kept, named ones 0 (the
    first dimension 0 when none is named), so that it still matches the declared shape."""
    dims = _dims(vi)
    shape = [d.dim_value if d.HasField("dim_value") else 0 for d in dims]
    if 0 not in shape and shape:
        shape[0] = 0
    return shape


def _shape_of(vi) -> list:
    """A value's declared shape for ``make_tensor_value_info``: ints and dimension names."""
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in _dims(vi)]


def _part_check(n: int) -> list:
    """Nodes turning the ``part`` input into ``part_checked`` (equal to it) through two
    ``Gather``s into ``arange(n)`` that fail unless ``0 <= part < n`` (Gather allows indices
    ``-n .. n-1``: the first catches ``part >= n``, the second, at ``n - 1 - part``, ``part < 0``)."""
    from onnx import helper, numpy_helper

    r = numpy_helper.from_array(np.arange(n, dtype=np.int64), "part_check/range")
    last = numpy_helper.from_array(np.array(n - 1, np.int64), "part_check/last")
    return [
        helper.make_node("Constant", [], ["part_check/r"], name="part_check/r", value=r),
        helper.make_node("Constant", [], ["part_check/n1"], name="part_check/n1", value=last),
        helper.make_node("Gather", ["part_check/r", PART_INPUT], ["part_check/g1"], name="part_check/below_n"),
        helper.make_node("Sub", ["part_check/n1", PART_INPUT], ["part_check/flip"], name="part_check/flip"),
        helper.make_node("Gather", ["part_check/r", "part_check/flip"], ["part_check/g2"], name="part_check/not_negative"),
        helper.make_node("Sub", ["part_check/n1", "part_check/g2"], ["part_check/back"], name="part_check/back"),
        helper.make_node("Max", ["part_check/g1", "part_check/back"], ["part_checked"], name="part_check"),
    ]


def _branch(model, index: int, all_outputs: list, outer: set[str]):
    """One part's graph as an ``If`` branch: its nodes and initializers with every internal
    name prefixed (names must be unique across nested graphs), reading the outer graph's
    inputs by name, returning ``all_outputs`` (its own, and empty tensors for the others)."""
    from onnx import helper, numpy_helper

    g = model.graph
    pre = f"p{index}/"

    def rn(name: str) -> str:
        return name if (not name or name in outer) else pre + name

    nodes = []
    for j, n in enumerate(g.node):
        m = helper.make_node(n.op_type, [rn(i) for i in n.input], [rn(o) for o in n.output],
                             name=pre + (n.name or f"{n.op_type}_{j}"), domain=n.domain)
        m.attribute.extend(n.attribute)
        nodes.append(m)
    inits = []
    for t in g.initializer:
        c = type(t)()
        c.CopyFrom(t)
        c.name = rn(t.name)
        inits.append(c)
    own = {o.name for o in g.output}
    outs = []
    for vi, elem in all_outputs:
        name = f"{pre}out/{vi.name}"
        if vi.name in own:
            nodes.append(helper.make_node("Identity", [rn(vi.name)], [name], name=f"{pre}id/{vi.name}"))
        else:
            shape = _empty_shape(vi)
            empty = numpy_helper.from_array(np.zeros(shape, helper.tensor_dtype_to_np_dtype(elem)), f"{pre}empty/{vi.name}")
            inits.append(empty)
            nodes.append(helper.make_node("Identity", [empty.name], [name], name=f"{pre}id/{vi.name}"))
        outs.append(helper.make_tensor_value_info(name, elem, [None] * len(_dims(vi))))
    return helper.make_graph(nodes, f"part{index}", [], outs, initializer=inits)


def compose_parts(models: list, opset: int):
    """One ``ModelProto`` that runs ``models[k]`` when fed ``part = k``.

    ``models``: ONNX ``ModelProto`` parts with disjoint input and output names (an input may
    be shared). The composed graph's inputs are ``part`` (int64 scalar) and every part's
    inputs, none with a default; its outputs, in order, every part's outputs, with the parts'
    shapes (named axes kept)."""
    from onnx import TensorProto, helper, numpy_helper

    inputs, outputs = {}, []
    for m in models:
        for vi in m.graph.input:
            inputs.setdefault(vi.name, vi)
        for vi in m.graph.output:
            outputs.append((vi, vi.type.tensor_type.elem_type))
    if len({vi.name for vi, _ in outputs}) != len(outputs):
        raise ValueError("compose_parts: the parts' output names overlap")
    outer = set(inputs) | {PART_INPUT}
    branches = [_branch(m, k, outputs, outer) for k, m in enumerate(models)]

    def select(k: int, prefix: str):
        """Nodes choosing among branches k.. (an If chain), writing outputs named with ``prefix``."""
        names = [f"{prefix}{vi.name}" for vi, _ in outputs]
        if k == len(branches) - 1:
            return branches[k], names
        const = helper.make_node("Constant", [], [f"{prefix}k{k}"], name=f"{prefix}k{k}",
                                 value=numpy_helper.from_array(np.array(k, np.int64)))
        cond = helper.make_node("Equal", ["part_checked", f"{prefix}k{k}"], [f"{prefix}is{k}"], name=f"{prefix}is{k}")
        rest, rest_names = select(k + 1, f"{prefix}r{k + 1}/")
        if k + 1 < len(branches) - 1:  # wrap the inner chain as the else branch's graph
            rest = helper.make_graph(rest, f"rest{k + 1}", [], [helper.make_tensor_value_info(n, e, [None] * len(_dims(vi)))
                                                                 for n, (vi, e) in zip(rest_names, outputs)])
        node = helper.make_node("If", [f"{prefix}is{k}"], names, name=f"{prefix}if{k}",
                                then_branch=branches[k], else_branch=rest)
        return [const, cond, node], names

    nodes, names = select(0, "sel/")
    nodes = _part_check(len(branches)) + nodes
    nodes.extend(helper.make_node("Identity", [n], [vi.name], name=f"out/{vi.name}")
                 for n, (vi, _) in zip(names, outputs))
    graph_inputs = [helper.make_tensor_value_info(PART_INPUT, TensorProto.INT64, [])] + list(inputs.values())
    graph_outputs = [helper.make_tensor_value_info(vi.name, e, _shape_of(vi)) for vi, e in outputs]
    graph = helper.make_graph(nodes, "markerdepth", graph_inputs, graph_outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = min(m.ir_version for m in models)
    return model
