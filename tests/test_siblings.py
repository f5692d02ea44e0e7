"""Sibling scripts diff cleanly: each SC script is its base plus the consolidation, and nothing else.

Outside the module docstring a sibling only adds lines, apart from the few base lines named in EDITABLE (the
update function that steps the consolidated optimizer gains `consolidation` as its last parameter, and its call);
inside the docstring the usage lines are the base's with the script name changed.
"""
import ast
import difflib
from pathlib import Path

import pytest

ALGORITHMS = Path(__file__).resolve().parent.parent / "algorithms"
MAX_CHANGED_LINES = 60  # the SC scripts: the chain, its flags for both geometries and the extra nets (~58 lines)
EDITABLE = {  # (base, sibling): the base lines (by a piece of their text) that the sibling may edit [, its line limit]
    ("td3.py", "td3_sc.py"): ("def update_critics(", "= update_critics("),
    ("sf.py", "sf_sc.py"): ("def update_sf(", "= update_sf("),
    ("dqn.py", "dqn_sc.py"): ("def update_q(", "= update_q("),
    ("dqn_sf.py", "dqn_sf_sc.py"): ("def update_sf(", "= update_sf("),
    ("td3.py", "td3_ewc.py"): ("def update_critics(", "= update_critics(", "def one_graph_updates(", "def critic_step(",
                               "= critic_step(", "actor_optimizer, args)]", 88),  # the EWC class: 37 lines
    ("sf.py", "sf_ewc.py"): ("def update_sf(", "= update_sf(", "def one_graph_updates(", "def critic_step(",
                             "= critic_step(", "w_optimizer, args)]", 97),  # + fisher_grad: L_psi is 0.5 mse
    ("dqn.py", "dqn_ewc.py"): ("def update_q(", "= update_q(", 73),  # add_penalty_grad as the bodies' (grads)
    ("dqn_sf.py", "dqn_sf_ewc.py"): ("def update_sf(", "= update_sf(", 73),
    ("td3.py", "td3_plast.py"): (71,),  # no base line edited; InjectedHead, inject() and the rebuilt one graph
    ("dqn.py", "dqn_plast.py"): (60,),
    # the ContinualBackprop class: ~36 lines; --compile compiles the update functions one by one (CBP's hooks)
    ("td3.py", "td3_cbp.py"): ("if args.cudagraphs:", "one_graph = args.compile and not args.cudagraphs", 72),
    ("dqn.py", "dqn_cbp.py"): (64,),
    # the forward pass reads psi through Recall (~25 lines); the chain is built without backflow
    ("sf_sc.py", "sf_sc_xattn.py"): ("def forward(self, x, a, w", "return tuple(head(h) @ w", "args.consolidation_lr,",
                                     "if args.cudagraphs:", "one_graph = args.compile and not args.cudagraphs",
                                     96),  # --compile: the update functions one by one (Recall's sync)  # + Recall.sync, as is under --compile; the mask (recall_mask, set_mask)
    ("dqn_sf_sc.py", "dqn_sf_sc_xattn.py"): ("def forward(self, x, w", "return self.sf(x, w) @ w",
                                             "args.c1, args.consolidation_lr, fused", 92),
}


def lines(name):
    return (ALGORITHMS / name).read_text().splitlines()


def docstring_end(name):
    """Index of the first line after the module docstring."""
    return ast.parse((ALGORITHMS / name).read_text()).body[0].end_lineno


def diff(a, b, start_a=0, start_b=0):
    """(removed base lines, added sibling lines) of the unified diff, each as (line number, text)."""
    la, lb = lines(a)[start_a:], lines(b)[start_b:]
    removed, added = [], []
    for tag, i1, i2, j1, j2 in difflib.SequenceMatcher(None, la, lb, autojunk=False).get_opcodes():
        removed += [(start_a + i + 1, la[i]) for i in range(i1, i2) if tag in ("replace", "delete")]
        added += [(start_b + j + 1, lb[j]) for j in range(j1, j2) if tag in ("replace", "insert")]
    return removed, added


@pytest.mark.parametrize("base, method", EDITABLE)
def test_sc_script_is_its_base_plus_the_method(base, method):
    removed, added = diff(base, method)
    allowed = [piece for piece in EDITABLE[base, method] if isinstance(piece, str)]
    limit = next((n for n in EDITABLE[base, method] if isinstance(n, int)), MAX_CHANGED_LINES)
    assert len(removed) + len(added) <= limit, f"diff {base} {method}: {len(removed) + len(added)} lines"
    added_text = "\n".join(text for _, text in added)
    marks = ("class EWC:", "ewc.add_penalty_grad()") if "_ewc" in method else ("Consolidation(", "consolidation.step()")
    marks = ("class InjectedHead(", "inject(networks") if "_plast" in method else marks
    marks = ("class ContinualBackprop:", "cbp.step(") if "_cbp" in method else marks
    marks = ("class Recall(", "torch.func.vmap(", "backflow=False") if "_xattn" in method else marks
    assert all(mark in added_text for mark in marks)  # the method is what it shows

    outside, _ = diff(base, method, docstring_end(base), docstring_end(method))
    edited = [(n, text) for n, text in outside if not any(piece in text for piece in allowed)]
    assert not edited, f"{method} edits base lines of {base} outside the docstring (add lines instead): {edited}"
    assert len(outside) <= len(allowed), outside


@pytest.mark.parametrize("base, method", EDITABLE)
def test_usage_lines_are_the_same_but_for_the_script_name(base, method):
    def usage(name):
        doc = lines(name)[: docstring_end(name)]
        return [line.replace(f"algorithms/{name}", "algorithms/X") for line in doc if "python algorithms/" in line]

    assert usage(base) and usage(base) == usage(method)


def test_the_diff_counts_and_sees_edits():
    assert diff("td3.py", "td3.py") == ([], [])
    removed, added = diff("td3.py", "sf.py")  # a different algorithm: many edited lines
    assert len(removed) > 20 and len(added) > 20
