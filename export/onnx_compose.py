"""Compose separately exported ONNX graphs into one graph that runs only the part asked for.

ONNX Runtime evaluates every node of a graph on every call, whatever outputs are requested;
a file holding the range model, the proposer and the patch network side by side therefore
pays for all three on each call (measured: the patch network's call 0.63 ms as part of such a
graph, 0.28 ms alone). Here each part becomes a branch of ``If`` nodes selected by an int64
scalar input ``part`` (0, 1, 2, ...): only the chosen branch runs. Every branch returns all
outputs of all parts (the others as empty tensors of the right rank), as ``If`` requires;
every data input gets a small default (an initializer of the same name), so a caller feeds
only ``part`` and the inputs of the part it wants. (Empty: every dimension 0.)
"""
from __future__ import annotations

import numpy as np

PART_INPUT = "part"


def _dims(value_info) -> list:
    return list(value_info.type.tensor_type.shape.dim)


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
    for n in g.node:
        m = helper.make_node(n.op_type, [rn(i) for i in n.input], [rn(o) for o in n.output],
                             name=pre + (n.name or n.op_type), domain=n.domain)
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
            shape = [0] * len(_dims(vi))
            empty = numpy_helper.from_array(np.zeros(shape, helper.tensor_dtype_to_np_dtype(elem)), f"{pre}empty/{vi.name}")
            inits.append(empty)
            nodes.append(helper.make_node("Identity", [empty.name], [name], name=f"{pre}id/{vi.name}"))
        outs.append(helper.make_tensor_value_info(name, elem, [None] * len(_dims(vi))))
    return helper.make_graph(nodes, f"part{index}", [], outs, initializer=inits)


def compose_parts(models: list, defaults: dict[str, np.ndarray], opset: int):
    """One ``ModelProto`` that runs ``models[k]`` when fed ``part = k``.

    ``models``: ONNX ``ModelProto`` parts with disjoint input and output names (an input may
    be shared); ``defaults``: a default array per input, used when the caller does not feed
    it. The composed graph's inputs are ``part`` (int64 scalar) and every part's inputs; its
    outputs, in order, every part's outputs."""
    from onnx import TensorProto, helper, numpy_helper

    inputs, outputs = {}, []
    for m in models:
        for vi in m.graph.input:
            inputs.setdefault(vi.name, vi)
        for vi in m.graph.output:
            outputs.append((vi, vi.type.tensor_type.elem_type))
    missing = set(inputs) - set(defaults)
    if missing:
        raise ValueError(f"compose_parts: no default for inputs {sorted(missing)}")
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
        cond = helper.make_node("Equal", [PART_INPUT, f"{prefix}k{k}"], [f"{prefix}is{k}"], name=f"{prefix}is{k}")
        rest, rest_names = select(k + 1, f"{prefix}r{k + 1}/")
        if k + 1 < len(branches) - 1:  # wrap the inner chain as the else branch's graph
            rest = helper.make_graph(rest, f"rest{k + 1}", [], [helper.make_tensor_value_info(n, e, [None] * len(_dims(vi)))
                                                                 for n, (vi, e) in zip(rest_names, outputs)])
        node = helper.make_node("If", [f"{prefix}is{k}"], names, name=f"{prefix}if{k}",
                                then_branch=branches[k], else_branch=rest)
        return [const, cond, node], names

    nodes, names = select(0, "sel/")
    nodes.extend(helper.make_node("Identity", [n], [vi.name], name=f"out/{vi.name}")
                 for n, (vi, _) in zip(names, outputs))
    graph_inputs = [helper.make_tensor_value_info(PART_INPUT, TensorProto.INT64, [])] + list(inputs.values())
    graph_outputs = [helper.make_tensor_value_info(vi.name, e, [None] * len(_dims(vi))) for vi, e in outputs]
    inits = [numpy_helper.from_array(np.asarray(defaults[n]), n) for n in inputs]
    graph = helper.make_graph(nodes, "markerdepth", graph_inputs, graph_outputs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = min(m.ir_version for m in models)
    return model
