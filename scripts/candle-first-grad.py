#!/usr/bin/env python3
"""Rewrites candle-core 0.10.2's src/backprop.rs so that the first gradient
reaching a node is stored as is, instead of being added into a fresh tensor
of zeros: the change huggingface/candle#3578 and #3822 propose upstream,
unreleased as of candle 0.11.1. It only serves to measure what such a
release would buy (scripts/candle-first-grad.sh); ccqd builds against
candle as released.
Usage: scripts/candle-first-grad.py IN OUT"""
import re, sys

src = open(sys.argv[1]).read()
# `let S = grads.or_insert(T)?;`, then lines that do not name S, then
# `*S = S.add(&G)?` or `*S = S.sub(&G)?` (with or without `;`).
pat = re.compile(
    r"^([ \t]*)let (\w+) = grads\.or_insert\((\w+)\)\?;\n"
    r"((?:[ \t]*let [^\n]*\n)*?)"
    r"([ \t]*)\*\2 = \2\.(add|sub)\(&(.+)\)\?(;?)\n",
    re.M,
)

def sub(m):
    lead, s, t, between, indent, op, g, semi = m.groups()
    if re.search(rf"\b{s}\b", between):
        return m.group(0)
    g = g.replace(f"{s}.dims()", f"{t}.dims()")  # S has T's shape
    if re.search(rf"\b{s}\b", g):
        return m.group(0)
    call = "accumulate" if op == "add" else "accumulate_neg"
    call = f"grads.{call}({t}, &{g})?{semi}\n"
    return f"{lead}{between.lstrip()}{indent}{call}" if between else f"{lead}{call}"

out, n = pat.subn(sub, src)
if n == 0:
    sys.exit("candle-first-grad.py: no gradient site matched: this rewrite is for candle-core 0.10.2's backprop.rs")
# The two GradStore methods the rewritten sites call: the same body, with
# `add` or `sub` for a later gradient and what a first one is stored as.
helper = '''    /// {doc}
    fn {name}(&mut self, tensor: &Tensor, grad: &Tensor) -> Result<()> {{
        use std::collections::hash_map::Entry;
        match self.0.entry(tensor.id()) {{
            Entry::Occupied(mut e) => {{
                let sum = e.get_mut();
                *sum = sum.{op}(grad)?;
            }}
            Entry::Vacant(e) => {{
                e.insert(grad.{first}()?);
            }}
        }}
        Ok(())
    }}

'''
helpers = helper.format(
    doc="Adds `grad` into the gradient of `tensor`; the first is stored as is.",
    name="accumulate", op="add", first="contiguous",
) + helper.format(
    doc="Subtracts `grad` from the gradient of `tensor`; the first is stored negated.",
    name="accumulate_neg", op="sub", first="neg",
)
anchor = "    fn or_insert(&mut self, tensor: &Tensor) -> Result<&mut Tensor> {"
assert out.count(anchor) == 1, "candle's GradStore::or_insert moved: this rewrite is for candle-core 0.10.2"
out = out.replace(anchor, helpers + anchor)
sys.stderr.write(f"backprop.rs: {n} gradient sites store their first gradient directly; "
                 f"{out.count('grads.or_insert(')} left as they were\n")
open(sys.argv[2], "w").write(out)
