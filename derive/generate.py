"""Generate ``generated/<mechanism>.py`` and ``generated/<mechanism>.md``.

    python -m derive --out generated        # what `make generate` runs
    python -m derive --check generated      # what `make check-generated` runs

Every mechanism module in ``derive/mechanisms/`` is checked (declared symbols),
differentiated, its closed forms verified, and rendered through the jinja2
templates in ``derive/templates/``.  Output is byte-for-byte deterministic.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import difflib
import hashlib
import importlib
import multiprocessing
import os
import pkgutil
import sys
import tempfile
from pathlib import Path

import jinja2
import sympy as sp

from derive import calculus, codegen, declarations, document, figure, verification
from derive.model import ClosedForm, GenerationError, Mechanism

ROOT = Path(__file__).resolve().parent
TEMPLATES = ROOT / "templates"


def discover() -> list[Mechanism]:
    """Every ``MECHANISM`` defined in a module of ``derive.mechanisms``, by name."""
    import derive.mechanisms as package

    found = []
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda i: i.name):
        module = importlib.import_module(f"derive.mechanisms.{info.name}")
        mech = getattr(module, "MECHANISM", None)
        if isinstance(mech, Mechanism):
            if mech.name != info.name:
                raise GenerationError(
                    f"derive/mechanisms/{info.name}.py defines mechanism {mech.name!r}; "
                    "the file and the mechanism must share a name"
                )
            found.append(mech)
    return found


def input_hash() -> str:
    """SHA-256 over our own inputs (derive/*.py, templates), never library versions."""
    h = hashlib.sha256()
    files = sorted(p for p in ROOT.rglob("*") if p.is_file() and p.suffix in (".py", ".jinja"))
    for path in files:
        h.update(path.relative_to(ROOT).as_posix().encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


def environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
        autoescape=False,
    )
    env.filters["block"] = _block
    return env


def _block(lines: list[str], width: int) -> str:
    """Indent each line (lines may hold newlines) by ``width`` spaces; no trailing newline."""
    parts = [part for line in lines for part in line.split("\n")]
    return "\n".join((" " * width + p) if p else "" for p in parts)


# --- Building the template context ----------------------------------------------


class Latex:
    """LaTeX for one mechanism, with its declared symbol names."""

    def __init__(self, mech: Mechanism) -> None:
        self.names: dict[sp.Symbol, str] = {}  # extra names; declared symbols print their own

    def __call__(self, expr: sp.Expr) -> str:
        return sp.latex(expr, symbol_names=self.names, order="old")

    def factor(self, expr: sp.Expr) -> str:
        """LaTeX of ``expr`` as a factor of a product, parenthesised where needed."""
        text = self(expr)
        if isinstance(expr, sp.Add) or expr.could_extract_minus_sign():
            return rf"\left({text}\right)"
        return text


def _function(name, args, doc, prelude, body, alloc, result, *, guarded=False, post=()):
    return {
        "name": name,
        "args": args,
        "doc": doc,
        "prelude": prelude,
        "body": body,
        "alloc": alloc,
        "result": result,
        "guarded": guarded,
        "post": list(post),
    }


def build(mech: Mechanism, *, cse: bool = True, verify: bool = True) -> dict:
    """Everything the templates need for one mechanism."""
    declarations.check_mechanism(mech)
    verifications = verification.verify(mech) if verify else []
    tex = Latex(mech)
    printer = codegen.Printer()
    P, J, X, C = mech.params, mech.joints, mech.pose, mech.constraints
    m = len(C)
    params = set(P)
    joints = set(J)
    pose = set(X)
    steps = mech.intermediates

    unpack_p = [f"{q.name} = _p[{i}]" for i, q in enumerate(P)]
    unpack_q = [f"{q.name} = _q[:, {i}]" for i, q in enumerate(J)]
    unpack_x = [f"{q.name} = _x[:, {i}]" for i, q in enumerate(X)]
    conv = {
        "p": "_p = np.asarray(p, dtype=np.float64)",
        "q": "_q = np.asarray(q, dtype=np.float64)",
        "x": "_x = np.asarray(x, dtype=np.float64)",
    }
    args_pqx = ["p", "q", "x"]
    prelude_pqx = [conv["p"], conv["q"], conv["x"], "_n = _q.shape[0]",
                   *unpack_p, *unpack_q, *unpack_x]
    shape_doc = [
        f"p : ({len(P)},) parameters in PARAMS order",
        f"q : (N, {len(J)}) joints in JOINTS order",
        f"x : (N, {len(X)}) poses in POSE order",
    ]
    defining = [f"{c.name}: ${tex(c.expr)} = 0$ ({c.comment})" for c in C]

    groups = {"params": P, "pose": X, "joints": J}
    partials = {g: calculus.jacobian(mech, qs) for g, qs in groups.items()}
    functions = []

    # linearize: residuals and the nonzero partials, each partial regrouped on its
    # function calls, one CSE over them and the points; constraints is cut from it
    # (the same statements, so the same bits).
    lin = [(f"_f[:, {i}]", c.expr) for i, c in enumerate(C)] + [
        (f"_jac[:, {i}, {j}]", codegen.gather(pt.result))
        for i, row in enumerate(partials["params"]) for j, pt in enumerate(row) if not pt.is_zero
    ]
    functions.append(_function(
        "constraints", args_pqx,
        [f"({'N'}, {m}) loop-closure residuals f ({m}) at N poses.", "", *defining, "",
         *shape_doc],
        prelude_pqx,
        codegen.build_shared_body(printer, lin, steps, params | joints | pose, "constraints",
                                  cse=cse, emit=[(i, f"_out[:, {i}]") for i in range(m)]),
        f"_out = np.empty((_n, {m}))", "_out",
    ))

    for g, qs in groups.items():
        entries = [
            (f"_out[:, {i}, {j}]", pt.result)
            for i, row in enumerate(partials[g]) for j, pt in enumerate(row) if not pt.is_zero
        ]
        functions.append(_function(
            f"jacobian_{g}", args_pqx,
            [f"(N, {m}, {len(qs)}) jacobian of f ({m}) wrt {g} ({len(qs)}).", "",
             f"Nonzero entries only ({len(entries)} of {m * len(qs)}); see "
             f"{mech.name}.md for each formula.", "", *defining, "", *shape_doc],
            prelude_pqx,
            codegen.build_body(printer, entries, steps, params | joints | pose,
                               f"jacobian_{g}", cse=cse),
            f"_out = np.zeros((_n, {m}, {len(qs)}))", "_out",
        ))

    functions.append(_function(
        "linearize", args_pqx,
        [f"Residuals f (N, {m}) and jacobian_params (N, {m}, {len(P)}) in one pass.", "",
         "The two share their subexpressions; this is what the Gauss-Newton runner calls.", "",
         *shape_doc],
        prelude_pqx,
        codegen.build_shared_body(printer, lin, steps, params | joints | pose, "linearize",
                                  cse=cse),
        f"_f = np.empty((_n, {m}))\n_jac = np.zeros((_n, {m}, {len(P)}))", "_f, _jac",
    ))

    # The same numbers laid out for speed (what pmcalib.solver calls): one array with
    # poses along the last axis, the residuals and then only the nonzero partials,
    # each regrouped on its function calls, and one CSE over them and the points.
    # A numeric factor common to a whole partial (the 2 of d|v|²) is left out of its
    # row and listed in SPARSE_ROW_SCALE: the solver puts it back in the 0/1 matrix
    # that picks the normal equations out of M Mᵀ, for free, and the row costs one
    # array operation less.
    nonzero = [pt for row in partials["params"] for pt in row if not pt.is_zero]
    rows = m + len(nonzero)
    factored = [codegen.gather(pt.result).as_content_primitive() for pt in nonzero]
    stacked = [(f"_out[{i}]", c.expr) for i, c in enumerate(C)] + [
        (f"_out[{m + k}]", rest) for k, (_, rest) in enumerate(factored)
    ]
    row_scale = [1] * m + [factor for factor, _ in factored]
    functions.append(_function(
        "linearize_sparse", args_pqx,
        [f"({rows}, N) residuals f ({m}) stacked over the nonzero entries of "
         f"jacobian_params ({len(nonzero)}).",
         "",
         f"Poses run along the last axis.  Rows 0..{m - 1} are f; then, constraint by",
         "constraint, df_i/dp_j for j in PARAMS_SPARSITY[i], each divided by its",
         "SPARSE_ROW_SCALE (a constant factor of the whole partial).  One product",
         "of this array with its transpose holds every term of the Gauss-Newton",
         "normal equations (pmcalib.solver).", "",
         *shape_doc],
        prelude_pqx,
        codegen.build_shared_body(printer, stacked, steps, params | joints | pose,
                                  "linearize_sparse", cse=cse),
        f"_out = np.empty(({rows}, _n))", "_out",
    ))

    # linearize_sparse's rows, then the nonzero partials wrt the pose and the joints
    # (unscaled): everything a weighted (errors-in-variables) step needs per pose, the
    # covariance of f under pose and joint noise included, from one CSE.
    noise_rows = [
        (g, i, j, pt) for g in ("pose", "joints")
        for i, row in enumerate(partials[g]) for j, pt in enumerate(row) if not pt.is_zero
    ]
    full = stacked + [(f"_out[{rows + k}]", codegen.gather(pt.result)) for k, (_, _, _, pt) in
                      enumerate(noise_rows)]
    functions.append(_function(
        "linearize_full", args_pqx,
        [f"({rows + len(noise_rows)}, N) the rows of linearize_sparse, then the nonzero "
         "partials of f wrt pose and joints.",
         "",
         f"Rows 0..{rows - 1} are linearize_sparse's (scaled by SPARSE_ROW_SCALE).  Then,",
         "constraint by constraint, df_i/dx_k for k in POSE_SPARSITY[i], and then",
         "df_i/dq_l for l in JOINTS_SPARSITY[i], unscaled: with them the covariance of",
         "f under pose and joint noise, J_x Σ_x J_xᵀ + J_q Σ_q J_qᵀ, needs no other call.", "",
         *shape_doc],
        prelude_pqx,
        codegen.build_shared_body(printer, full, steps, params | joints | pose,
                                  "linearize_full", cse=cse),
        f"_out = np.empty(({rows + len(noise_rows)}, _n))", "_out",
    ))

    def closed(form: ClosedForm | None, fname: str, given, given_name, solved, mode_arg):
        if form is None:
            return None
        given_symbols = set(given)
        modes = list(form.modes)
        if not modes:
            unpack_m = []  # a single branch: the argument is accepted and ignored
        elif len(modes) == 1:
            unpack_m = [f"{modes[0].name} = np.asarray({mode_arg}, dtype=np.float64)"]
        else:
            unpack_m = [f"_m = np.asarray({mode_arg}, dtype=np.float64)"] + [
                f"{s.name} = _m[..., {i}]" for i, s in enumerate(modes)
            ]
        arr = "_x" if given_name == "x" else "_q"
        prelude = [conv["p"], conv[given_name], f"_n = {arr}.shape[0]", *unpack_p,
                   *(unpack_x if given_name == "x" else unpack_q), *unpack_m]
        outs = [(f"_out[:, {i}]", form.outputs[o]) for i, o in enumerate(solved)]
        post = [f"_out[:, {i}] = _wrap(_out[:, {i}])" for i, o in enumerate(solved)
                if o in form.wrap]
        post.append("_out[~np.isfinite(_out).all(axis=1)] = np.nan")
        body = codegen.build_body(printer, outs, form.steps,
                                  params | given_symbols | set(modes), fname, cse=cse)
        mode_doc = ", ".join(mq.name for mq in form.modes)
        doc = [
            f"(N, {len(solved)}) {'joints' if fname.startswith('inverse') else 'poses'} "
            f"from {'poses' if given_name == 'x' else 'joints'}; NaN rows where unreachable.",
            "",
            f"p : ({len(P)},) parameters in PARAMS order",
            f"{given_name} : (N, {len(given)}) "
            f"{'poses in POSE' if given_name == 'x' else 'joints in JOINTS'} order",
            f"{mode_arg} : the branch signs ({mode_doc}), each +1 or -1" if modes else
            f"{mode_arg} : ignored (a single branch; accepted so every mechanism is called alike)",
        ]
        return _function(fname, ["p", given_name, mode_arg], doc, prelude, body,
                         f"_out = np.empty((_n, {len(solved)}))", "_out",
                         guarded=True, post=post)

    for fn in (
        closed(mech.inverse_kinematics, "inverse_kinematics", X, "x", J, "working"),
        closed(mech.forward_kinematics, "forward_kinematics", J, "q", X, "assembly"),
    ):
        if fn is not None:
            functions.append(fn)

    if mech.drawing is not None:
        names = list(mech.drawing.points)
        outs = []
        for i, n in enumerate(names):
            px, py = mech.drawing.points[n]
            outs += [(f"_out[:, {i}, 0]", px), (f"_out[:, {i}, 1]", py)]
        functions.append(_function(
            "drawing_points", args_pqx,
            [f"(N, {len(names)}, 2) the points DRAWING_POINTS of the mechanism in each pose.",
             "", *shape_doc],
            prelude_pqx,
            codegen.build_body(printer, outs, steps, params | joints | pose, "drawing_points",
                               cse=cse),
            f"_out = np.empty((_n, {len(names)}, 2))", "_out",
        ))

    sparsity = [
        [j for j, pt in enumerate(row) if not pt.is_zero] for row in partials["params"]
    ]
    noise_sparsity = {
        g: [[j for j, pt in enumerate(row) if not pt.is_zero] for row in partials[g]]
        for g in ("pose", "joints")
    }
    by_label = {v.label: v for v in verifications}
    closed_forms = [
        (label, form, by_label[label])
        for label, form in (("inverse kinematics", mech.inverse_kinematics),
                            ("forward kinematics", mech.forward_kinematics))
        if form is not None and label in by_label
    ]
    return {
        **document.context(mech, tex, partials, sparsity),
        "closed_forms": closed_forms,
        "mech": mech,
        "tex": tex,
        "functions": functions,
        "imports": printer.used(),
        "partials": partials,
        "groups": groups,
        "sparsity": sparsity,
        "pose_sparsity": noise_sparsity["pose"],
        "joints_sparsity": noise_sparsity["joints"],
        "row_scale": row_scale,
        "verifications": verifications,
        "angles": [q.name for q in mech.inputs if q.unit == "rad"],
    }


_PENDING: list[Mechanism] = []


def _render_one(index: int, out: str, cse: bool, digest: str) -> list[str]:
    """Build and write the files of ``_PENDING[index]``; return their paths."""
    mech = _PENDING[index]
    env = environment()
    ctx = build(mech, cse=cse)
    ctx["input_hash"] = digest
    written = []
    for template, suffix in (("mechanism.py.jinja", ".py"), ("mechanism.md.jinja", ".md")):
        text = env.get_template(template).render(**ctx)
        path = Path(out) / f"{mech.name}{suffix}"
        path.write_text(text, encoding="utf-8", newline="\n")
        written.append(str(path))
    if ctx["figure"] is not None:
        written.append(str(figure.write(mech, ctx["tex"], Path(out) / ctx["figure"])))
    return written


def render(mechanisms: list[Mechanism], out: Path, *, cse: bool = True) -> list[Path]:
    """Write every output file for ``mechanisms`` into ``out``; return their paths.

    Mechanisms are independent, so with several of them and more than one core
    each is built in a forked worker process; the output does not depend on it.
    """
    digest = input_hash()
    out.mkdir(parents=True, exist_ok=True)
    _PENDING[:] = mechanisms
    jobs = range(len(mechanisms))
    workers = min(len(mechanisms), os.cpu_count() or 1)
    if workers > 1 and "fork" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("fork")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
            results = list(pool.map(_render_one, jobs, [str(out)] * len(jobs),
                                    [cse] * len(jobs), [digest] * len(jobs)))
    else:
        results = [_render_one(i, str(out), cse, digest) for i in jobs]
    written = [Path(p) for paths in results for p in paths]
    init = environment().get_template("__init__.py.jinja").render(
        names=[m.name for m in mechanisms], input_hash=digest)
    (out / "__init__.py").write_text(init, encoding="utf-8", newline="\n")
    written.append(out / "__init__.py")
    return written


def check(target: Path) -> int:
    """Regenerate into a temporary folder and diff against ``target``."""
    with tempfile.TemporaryDirectory() as tmp:
        fresh = render(discover(), Path(tmp))
        fresh_names = {p.name for p in fresh}
        committed = {p.name for p in target.glob("*") if p.suffix in (".py", ".md", ".png")}
        problems = 0
        for name in sorted(fresh_names | committed):
            new = Path(tmp) / name
            old = target / name
            if name.endswith(".png"):  # figures: byte for byte
                if not (old.exists() and new.exists() and old.read_bytes() == new.read_bytes()):
                    problems += 1
                    print(f"{target.name}/{name}: figure differs from the regenerated one")
                continue
            a = old.read_text(encoding="utf-8").splitlines(keepends=True) if old.exists() else []
            b = new.read_text(encoding="utf-8").splitlines(keepends=True) if new.exists() else []
            if a != b:
                problems += 1
                sys.stdout.writelines(difflib.unified_diff(
                    a, b, fromfile=f"{target.name}/{name} (committed)",
                    tofile=f"{target.name}/{name} (regenerated)"))
    if problems:
        print(f"\n{problems} generated file(s) differ from derive/ and its templates; "
              "run `make generate` and commit generated/.", file=sys.stderr)
        return 1
    print(f"{target}/ is up to date ({len(fresh_names)} files).")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m derive", description=__doc__.split("\n")[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--out", type=Path, help="write the generated files here")
    group.add_argument("--check", type=Path, help="fail if this folder is not up to date")
    parser.add_argument("--no-cse", action="store_true", help="emit without common "
                        "subexpression elimination (for testing)")
    args = parser.parse_args(argv)
    try:
        if args.check is not None:
            return check(args.check)
        for path in render(discover(), args.out, cse=not args.no_cse):
            print(f"wrote {path}")
    except GenerationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0
