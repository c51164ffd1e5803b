"""The front page stays short and the links of README.md and docs/*.md resolve.

A relative Markdown link (`[text](path)`, `![alt](path)`, `[ref]: path`) must name a file
or folder that exists, relative to the page that holds it, and its `#anchor`, on a Markdown
page (or a pure `#anchor` on the page itself), a heading of that page, by GitHub's slug rule;
http(s) / mailto links are not checked. Links inside code (fenced blocks, `inline code`) are
not links.

docs/performance.md and docs/fidelity.md are written in parallel with the rest of the
manual: while one of them is absent, a link to it skips the check of its page (with a
message) instead of failing it; every other missing target fails.
"""
import json
import re
import unicodedata
from pathlib import Path
from urllib.parse import unquote

import pytest
from script_loader import load_script

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MAX_README_LINES = 250
PENDING = {ROOT / "docs" / "performance.md", ROOT / "docs" / "fidelity.md"}

PAGES = [README] + sorted((ROOT / "docs").glob("*.md"))

FENCE = re.compile(r"^ {0,3}(```|~~~).*?^ {0,3}\1[^\n]*$", re.S | re.M)
INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1", re.S)
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*(<[^>]*>|[^\s)]+)(?:\s+(?:\"[^\"]*\"|'[^']*'|\([^)]*\)))?\s*\)")
REF_LINK = re.compile(r"^ {0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)", re.M)
EXTERNAL = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|//)", re.I)  # http:, https:, mailto:, ...


def _links(text: str) -> list:
    text = FENCE.sub("", text)
    text = INLINE_CODE.sub("", text)
    targets = [m.group(1) for m in INLINE_LINK.finditer(text)] + [m.group(1) for m in REF_LINK.finditer(text)]
    return [t[1:-1] if t.startswith("<") and t.endswith(">") else t for t in targets]


def _local_target(page: Path, link: str):
    """-> the path a relative link names, or None for external and pure-anchor links."""
    if not link or link.startswith("#") or EXTERNAL.match(link):
        return None
    path = unquote(link.split("#", 1)[0].split("?", 1)[0])
    if not path:
        return None
    return (ROOT / path.lstrip("/")) if path.startswith("/") else (page.parent / path)


HEADING = re.compile(r"^ {0,3}(#{1,6})[ \t]+(.+?)[ \t#]*$", re.M)


def _anchors(text: str) -> set:
    """GitHub's heading ids: the heading as rendered (code spans and links by their text), lower case, only letters,
    marks, decimal digits, `_`, `-` and spaces kept (so `m²` -> `m`), spaces to `-`, `-1`, `-2`, ... on repeats."""
    seen, out = {}, set()
    for m in HEADING.finditer(FENCE.sub("", text)):
        shown = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", INLINE_CODE.sub(lambda c: c.group(0).strip("`"), m.group(2)))
        kept = "".join(ch for ch in shown.lower()
                       if ch in "_- " or unicodedata.category(ch)[0] in "LM" or unicodedata.category(ch) == "Nd")
        slug = kept.replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_readme_is_short():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines; keep it at most {MAX_README_LINES} and move detail into docs/"


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_relative_links_resolve(page):
    broken, pending, bad_anchor, anchors = [], [], [], {}
    for link in _links(page.read_text(encoding="utf-8")):
        target = _local_target(page, link)
        if target is not None and not target.exists():
            (pending if target.resolve() in PENDING else broken).append(link)
            continue
        target = target or page  # a pure `#anchor` names a heading of this page
        if "#" in link and not EXTERNAL.match(link) and target.suffix == ".md":
            if target not in anchors:
                anchors[target] = _anchors(target.read_text(encoding="utf-8"))
            if unquote(link.split("#", 1)[1]) not in anchors[target]:
                bad_anchor.append(link)
    assert not broken, f"{page.relative_to(ROOT)}: links to files that do not exist: {broken}"
    assert not bad_anchor, f"{page.relative_to(ROOT)}: links to headings that do not exist: {bad_anchor}"
    if pending:
        pytest.skip(f"{page.relative_to(ROOT)}: links to pages not written yet: {sorted(set(pending))}")


def test_every_docs_page_is_linked_from_the_readme():
    linked = {_local_target(README, link) for link in _links(README.read_text(encoding="utf-8"))}
    linked = {p.resolve() for p in linked if p is not None}
    missing = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "docs").glob("*.md")) if p.resolve() not in linked]
    assert not missing, f"docs pages the README does not link to: {missing}"


def test_link_checker_itself(tmp_path):
    text = (
        "[a](docs/x.md#sec) ![img](pic.png \"title\") [web](https://example.org) [anchor](#top)\n"
        "`[not](a-link.md)`\n```\n[nor](this.md)\n```\n[ref]: <ref target.md>\n"
    )
    assert _links(text) == ["docs/x.md#sec", "pic.png", "https://example.org", "#top", "ref target.md"]
    page = tmp_path / "README.md"
    assert _local_target(page, "#top") is None
    assert _local_target(page, "https://example.org") is None
    assert _local_target(page, "docs/x.md#sec") == tmp_path / "docs" / "x.md"
    heads = "# Top\n## The flag (`observed_collisions=True`)\n```\n# not a heading\n```\n## Top\n### v9's targets, 2 / 3 s\n"
    heads += "## A [b](#c) link\n## CD (m²)\n"
    assert _anchors(heads) == {"top", "the-flag-observed_collisionstrue", "top-1", "v9s-targets-2--3-s", "a-b-link", "cd-m"}


def test_readme_results_table_is_generated_from_the_evaluation_files():
    """The front page's fidelity table is `benchmarks/results_table.py` over docs/results/eval_paired_v*.json
    (both histories on the same scenes)."""
    rt = load_script("benchmarks/results_table.py")
    versions = ("v1", "v7", "v8", "v9", "v5_fast")
    files = [ROOT / "docs" / "results" / f"eval_paired_{v}.json" for v in versions]
    lines = rt.table(files, ["v1", "v7", "v8", "v9", "fast (v5)"])
    readme = README.read_text(encoding="utf-8").splitlines()
    missing = [ln for ln in lines if ln not in readme]
    assert not missing, f"README results table differs from the evaluation files (regenerate it): {missing}"
    assert len(lines) == 12  # header, rule, 5 models x 2 histories
    for f in files:  # paired: the LiDAR copy reads only "now" and the future, so it scores the same for both
        sim = json.loads(f.read_text())["simulator"]
        assert sim["1 s"]["LiDAR copy, logged"]["cd"] == sim["3 s"]["LiDAR copy, logged"]["cd"], f.name


@pytest.mark.parametrize("runs, labels", [(("v2", "v4"), ["v2", "v4"]),
                                          (("v4", "v4_per_horizon"), ["v4 (-0.5)", "per horizon"]),
                                          (("v4", "v5_fast"), ["v4", "v5"]),
                                          (("v4", "v5_fast", "v5_fast3000"), ["v4", "v5", "v5, 3000 steps"]),
                                          (("v4", "ft_voxel", "ft_mixed"), ["v4", "+400 cubes", "+400 mixed"]),
                                          (("v4", "ft_cam128", "v6"), ["v4", "+400 at 128 x 224", "v6"]),
                                          (("paired_v4", "paired_v6", "paired_v5_fast"), ["v4", "v6", "fast"]),
                                          (("val_cf_v6", "val_cf_logged", "val_cf_cf50"), ["v6", "+400 logged", "+400 cf50"]),
                                          (("paired_v6", "test_cf_logged", "paired_v7_th065"), ["v6", "+400 logged", "v7"]),
                                          (("paired_v9_th025", "paired_v8_more", "paired_v8"), ["v9", "v8 + 400", "v8"])])
def test_fidelity_page_tables_are_generated_from_the_evaluation_files(runs, labels):
    rt = load_script("benchmarks/results_table.py")
    files = [ROOT / "docs" / "results" / f"eval_{v}.json" for v in runs]
    lines = rt.horizon_table(files, labels)
    page = (ROOT / "docs" / "fidelity.md").read_text(encoding="utf-8").splitlines()
    missing = [ln for ln in lines if ln not in page]
    assert len(lines) == 8 and not missing, f"docs/fidelity.md table of {runs} differs from the evaluation files: {missing}"


@pytest.mark.parametrize("runs, labels", [
    (("planning_safety_v2", "planning_safety_v4"), ("v2", "v4")),  # v3 is on fidelity.md
    (("planning_val_v4_no_anchors", "planning_val_v4_anchors"), ("no anchors", "speed anchors")),
    (("planning_safety_v4", "planning_safety_v4_anchors"), ("v4", "v4 + speed anchors")),
    (("planning_safety_v4_anchors", "planning_safety_v4_alpha025"), ("CVaR 0.2", "CVaR 0.25")),
    (("planning_ppo16k_v4", "planning_ppo_residual16k_v4"), ("PPO", "residual PPO")),
    (("planning_ppo_residual16k_v4", "planning_ppo_residual16k_v7"), ("v4", "v7")),
    (("planning_ppo_residual16k_v7", "planning_ppo_residual16k_v8"), ("v7", "v8")),
    (("planning_ppo_residual16k_v8", "planning_ppo_residual16k_v9"), ("v8", "v9")),
    (("planning_ppo_residual16k_v9", "planning_ppo_residual16k_v9_testtowns"), ("default towns", "test towns")),
    (("planning_ppo_residual16k_v9_testtowns", "planning_ppo_residual16k_v9_testtowns_seed16",
      "planning_ppo_residual16k_v9_testtowns_seed32"), ("episodes 0-15", "episodes 16-31", "episodes 32-47")),
    (("planning_val_v4_mppi_alpha02", "planning_val_v4_mppi_alpha025"), ("MPPI, CVaR 0.2", "MPPI, CVaR 0.25")),
    (("planning_safety_v4_alpha025", "planning_safety_v5_fast"), ("v4", "fast (v5)")),
    (("planning_safety_v4_alpha025", "planning_safety_v6"), ("v4", "v6")),
    (("planning_safety_v6", "planning_safety_v7"), ("v6", "v7")),
    (("planning_safety_v7", "planning_safety_v7_testtowns"), ("default towns", "test towns")),
    (("planning_safety_v7", "planning_safety_v8"), ("v7", "v8")),
    (("planning_safety_v8", "planning_safety_v8_testtowns"), ("default towns", "test towns")),
    (("planning_safety_v8_testtowns", "planning_safety_v9_testtowns"), ("v8", "v9")),
    (("planning_safety_v9_testtowns", "planning_safety_v9_testtowns_seed16", "planning_safety_v9_testtowns_seed32"),
     ("episodes 0-15", "episodes 16-31", "episodes 32-47")),
    (("planning_safety_v8", "planning_safety_v9"), ("v8", "v9")),
    (("planning_safety_v9", "planning_safety_v9_seed16", "planning_safety_v9_seed32"), ("episodes 0-15", "episodes 16-31", "episodes 32-47")),
    (("planning_val_v8_alpha025", "planning_val_v9"), ("v8", "v9")),
    (("planning_val_v8_alpha025", "planning_val_v8_alpha03"), ("CVaR 0.25", "CVaR 0.3")),
    (("planning_observed_v8_testtowns", "planning_observed_v8_default", "planning_observed_v8_val"),
     ("test towns", "default towns", "validation")),
    (("planning_observed_v9_testtowns", "planning_observed_v9_default", "planning_observed_v9_val"),
     ("test towns", "default towns", "validation")),
    (("planning_observed_v9_testtowns_seed16", "planning_observed_v9_default_seed16"),
     ("test towns, episodes 16-31", "default towns, episodes 16-31")),
    (("planning_ppo_residual16k_v9", "planning_ppo_residual16k_v9_seed16"), ("episodes 0-15", "episodes 16-31")),
])
def test_planners_page_tables_are_generated_from_the_planning_files(runs, labels):
    """docs/planners.md's planning tables are `benchmarks/planning_table.py` over docs/results/planning_*.json."""
    pt = load_script("benchmarks/planning_table.py")
    files = [ROOT / "docs" / "results" / f"{v}.json" for v in runs]
    lines = pt.table(files, list(labels))
    page = (ROOT / "docs" / "planners.md").read_text(encoding="utf-8").splitlines()
    missing = [ln for ln in lines if ln not in page]
    assert not missing, f"docs/planners.md planning table differs from the result files (regenerate it): {missing}"




@pytest.mark.parametrize("bench, render, result", [
    ("bench_train_vs_commit", lambda m, d: m.table(d["times"], d["rounds"] * d["steps"]), "bench_train"),
    ("bench_env", lambda m, d: m.table(d["rows"]), "bench_env"),
    ("bench_model", lambda m, d: m.markdown(d["phases"], d["rows"]), "bench_model"),
    ("bench_train_vs_commit", lambda m, d: m.table(d["times"], d["rounds"] * d["steps"]), "bench_train_amd"),
    ("bench_env", lambda m, d: m.table(d["rows"]), "bench_env_amd"),
    ("bench_model", lambda m, d: m.markdown(d["phases"], d["rows"]), "bench_model_amd"),
    ("bench_env", lambda m, d: m.table(d["rows"]), "bench_env_decoder_depth_amd"),
    ("bench_train_vs_commit", lambda m, d: m.table(d["times"], d["rounds"] * d["steps"]), "bench_train_amd_simd"),
    ("bench_env", lambda m, d: m.table(d["rows"]), "bench_env_amd_simd"),
    ("bench_model", lambda m, d: m.markdown(d["phases"], d["rows"]), "bench_model_amd_simd"),
    ("bench_kernels", lambda m, d: m.table(d["times"]), "bench_kernels_amd"),
    ("bench_env", lambda m, d: m.table(d["rows"]), "bench_env_amd_pinned"),
    ("bench_env", lambda m, d: m.table(d["rows"]), "bench_env_decoder_depth_amd_pinned"),
    ("bench_env", lambda m, d: m.table(d["rows"]), "bench_env_amd_best5"),
    ("bench_train_vs_commit", lambda m, d: m.table(d["times"], d["rounds"] * d["steps"]), "bench_train_cpu_v8_amd"),
    ("bench_train_vs_commit", lambda m, d: m.table(d["times"], d["rounds"] * d["steps"]), "bench_train_cpu_v2_amd"),
])
def test_performance_page_tables_are_generated_from_the_benchmark_files(bench, render, result):
    """docs/performance.md's timing tables are the benchmarks' own tables over docs/results/bench_*.json."""
    short = result
    data = json.loads((ROOT / "docs" / "results" / f"{short}.json").read_text())
    lines = [ln for ln in render(load_script(f"benchmarks/{bench}.py"), data) if ln.startswith("|")]
    page = (ROOT / "docs" / "performance.md").read_text(encoding="utf-8").splitlines()
    missing = [ln for ln in lines if ln not in page]
    assert lines and not missing, f"docs/performance.md differs from docs/results/{short}.json (regenerate it): {missing}"


def test_fidelity_page_128_table_is_the_benchmark_file():
    """docs/fidelity.md's 128^2 cost table is bench_model's table over docs/results/bench_model_amd_bev128.json."""
    d = json.loads((ROOT / "docs" / "results" / "bench_model_amd_bev128.json").read_text())
    lines = ["  " + ln for ln in load_script("benchmarks/bench_model.py").markdown(d["phases"], d["rows"])]
    page = (ROOT / "docs" / "fidelity.md").read_text(encoding="utf-8").splitlines()
    assert "--bev-size 128" in d["command"] and not [ln for ln in lines if ln not in page]


def test_training_page_v1_tables_are_the_evaluate_tables_of_its_json():
    """docs/training.md's v1 result tables are `vidar_world.evaluate.markdown_table` over docs/eval_results.json."""
    from vidar_world.evaluate import markdown_table

    generated = markdown_table(json.loads((ROOT / "docs" / "eval_results.json").read_text())).splitlines()
    page = (ROOT / "docs" / "training.md").read_text(encoding="utf-8").splitlines()
    a, b = page.index("## Results on the SynthTown test towns (v1, paper protocol)"), page.index("## Against the targets")
    rows = [ln for ln in page[a:b] if ln.startswith("|") and not ln.startswith("|---")]
    missing = [ln for ln in rows if ln not in generated]
    assert len(rows) >= 10 and not missing, f"docs/training.md differs from docs/eval_results.json: {missing}"


def _readme_row(start: str) -> str:
    rows = [ln for ln in README.read_text(encoding="utf-8").splitlines() if ln.startswith(start)]
    assert len(rows) == 1, f"README: expected one row starting {start!r}"
    return rows[0]


def test_readme_summary_rows_restate_their_result_files():
    """The README's speed and planning rows quote docs/results/bench_*.json and the v9 planning files
    (planning_safety_v9*, planning_ppo_residual16k_v9*, planning_observed_v9_*)."""
    bt = json.loads((ROOT / "docs" / "results" / "bench_train.json").read_text())["times"]
    mean = {k: sum(v) / len(v) for k, v in bt.items()}
    v1, auto = next(iter(mean.values())), list(mean.values())[-1]
    assert (f"{v1:.2f} s (v1 code) -> {auto:.2f} s (fused CPU kernels + bf16), {v1 / auto:.2f}x"
            in _readme_row("| Training step"))
    amd = json.loads((ROOT / "docs" / "results" / "bench_train_amd_simd.json").read_text())["times"]
    v1_amd, fp32_amd = (sum(amd[k]) / len(amd[k]) for k in ("1226a5c (fp32)", "this checkout, fp32"))
    assert (f"{v1_amd:.2f} s -> {fp32_amd:.2f} s in fp32, {v1_amd / fp32_amd:.2f}x" in _readme_row("| Training step"))
    env = {(name, n): r for name, n, r in json.loads((ROOT / "docs" / "results" / "bench_env.json").read_text())["rows"]}
    im = [env[("ViDAR-Imagine-v0", n)]["steps_per_s"] for n in (1, 8, 32)]
    st = env[("SynthTown-v0 (ray casts)", 1)]
    ratio = env[("ViDAR-Imagine-v0", 1)]["ms_per_vec_step"] / st["ms_per_vec_step"]
    assert (f"{im[0]:.1f} / {im[1]:.1f} / {im[2]:.1f} steps/s at N = 1 / 8 / 32 vs {st['steps_per_s']:.0f} at N = 1: "
            f"an imagined step costs {ratio:.2f}x a true one" in _readme_row("| Imagined env steps"))
    from vidar_world.policies.scoring import episode_summary

    res = ROOT / "docs" / "results"
    row = _readme_row("| Planning in")
    held_part, default_part = row.split("Default towns:")  # each town set's numbers, from its own files

    def summaries(name):
        return {k: episode_summary(v) for k, v in json.loads((res / f"{name}.json").read_text())["results"].items()}

    def share(s, k):
        return round(100 * s[k]["progress"] / s["cem_truth"]["progress"])

    def pooled(names, keys):  # one summary over several files' episodes
        runs = [json.loads((res / f"{n}.json").read_text())["results"] for n in names]
        return {k: episode_summary(sum((r[k] for r in runs), [])) for k in keys}

    held_run = json.loads((res / "planning_safety_v9_testtowns.json").read_text())
    assert all(src["args"]["town_seeds"] == "2000000,2000001,2000002,2000003"  # the test split's towns, as the row says
               for src in held_run["sources"].values())
    held = summaries("planning_safety_v9_testtowns")
    lo, hi = sorted(share(held, k) for k in ("cem_risk", "mppi_risk"))
    assert (f"CEM {held['cem_risk']['success']}/16 ({held['cem_risk']['own']} own collision) and MPPI "
            f"{held['mppi_risk']['success']}/16 ({held['mppi_risk']['own']} own)" in held_part)
    assert f"at {lo}-{hi}% of the true-world planner's progress (it owns {'none' if held['cem_truth']['own'] == 0 else 'some'})" in held_part
    sets = ("", "_seed16", "_seed32")  # env seeds 0-15, 16-31, 32-47
    ppo_runs = [f"planning_ppo_residual16k_v9_testtowns{x}" for x in sets]
    for name, seed in zip(ppo_runs + [f"planning_safety_v9_testtowns{x}" for x in sets[1:]], (0, 16, 32, 16, 32)):
        a = json.loads((res / f"{name}.json").read_text())["args"]  # the test towns; PPO trained in the default ones
        assert (a["town_seeds"], a.get("ppo_town_seeds"), a["seed"], a["episodes"]) == (
            "2000000,2000001,2000002,2000003", None, seed, 16), name
        assert a["ppo_steps"] == 16384 or "ppo" not in a["policies"], name
    ppo48 = pooled(ppo_runs, ("ppo_residual", "lane_keeping"))
    r, lk = ppo48["ppo_residual"], ppo48["lane_keeping"]
    assert (f"(three agents, 48 test episodes) {r['success']}/48 ({r['own']} own, {r['unavoidable']} unavoidable) at "
            f"{r['progress']:.1f} m against lane keeping's {lk['progress']:.1f} m ({lk['success']}/48, {lk['own']} own") in held_part
    all48 = pooled([f"planning_safety_v9_testtowns{x}" for x in sets], ("cem_risk", "cem_truth"))
    c = all48["cem_risk"]
    assert (f"over 48 test episodes (two more sets of 16) CEM is {c['success']}/48 with {c['own']} own collision at "
            f"{share(all48, 'cem_risk')}%") in held_part
    s = summaries("planning_safety_v9")  # the default towns
    for k, name in (("cem_risk", "CEM"), ("mppi_risk", "MPPI"), ("cem_imagined", "CEM on the imagined points")):
        assert f"{name} {s[k]['success']}/16 ({s[k]['own']} own" in default_part, k
    lo, hi = sorted(share(s, k) for k in ("cem_risk", "mppi_risk"))
    assert f"at {lo}-{hi}%" in default_part
    from vidar_world.policies.scoring import UNAVOIDABLE

    runs = json.loads((res / "planning_safety_v9.json").read_text())["results"]
    own_hits = [r.get("obstacle") for r in runs["cem_risk"] if r["collision"] and r["cause"] not in UNAVOIDABLE]
    assert "own, all poles)" in default_part and len(own_hits) == s["cem_risk"]["own"] and all(h == ["pole"] for h in own_hits)
    d48 = pooled([f"planning_safety_v9{x}" for x in sets], ("cem_risk", "cem_truth"))
    own48 = [r for x in sets for r in json.loads((res / f"planning_safety_v9{x}.json").read_text())["results"]["cem_risk"]
             if r["collision"] and r["cause"] not in UNAVOIDABLE]
    kinds = (sum(r.get("obstacle") == ["pole"] for r in own48), sum(r["cause"] == "car" for r in own48))
    assert (f"over 48 default episodes CEM is {d48['cem_risk']['success']}/48 with {d48['cem_risk']['own']} own collisions "
            f"({kinds[0]} poles, {kinds[1]} moving cars) at {share(d48, 'cem_risk')}%") in default_part
    for name, seed in (("planning_ppo_residual16k_v9", 0), ("planning_ppo_residual16k_v9_seed16", 16)):  # default towns
        a = json.loads((res / f"{name}.json").read_text())["args"]
        assert (a["town_seeds"], a.get("ppo_town_seeds"), a["seed"], a["episodes"], a["ppo_steps"]) == (None, None, seed, 16, 16384)
    p32 = pooled(["planning_ppo_residual16k_v9", "planning_ppo_residual16k_v9_seed16"], ("ppo_residual", "lane_keeping"))
    r, lk = p32["ppo_residual"], p32["lane_keeping"]
    assert (f"PPO (two agents, 32 episodes) {r['success']}/32 ({r['own']} own, {r['unavoidable']} unavoidable) at "
            f"{r['progress']:.1f} m against lane keeping's {lk['progress']:.1f} m ({lk['success']}/32, {lk['own']} own)") in default_part
    obs = _readme_row("| Planning on imagination and the ego's own LiDAR sweeps")
    for name, where in (("testtowns", "on the test towns"), ("default", "on the default towns"), ("val", "on the validation episodes")):
        o = summaries(f"planning_observed_v9_{name}")
        k = "cem_risk_obs + moving + free"
        own = "with no collision" if o[k]["own"] + o[k]["unavoidable"] == 0 else f"({o[k]['own']} own)"
        assert f"{o[k]['success']}/16 {own} at {share(o, k)}% {where}" in obs, name
    alone = [summaries(f"planning_observed_v8_{n}") for n in ("testtowns", "default", "val")]  # no model: v8's runs
    k = "cem_observed + moving (no model)"
    assert all(a[k]["own"] == 0 for a in alone)
    lo, hi = min(share(a, k) for a in alone), max(share(a, k) for a in alone)
    assert f"no own collision at {lo}-{hi}% on the three sets" in obs
    depth = {name: r for name, n, r in json.loads((res / "bench_env_decoder_depth_amd.json").read_text())["rows"] if n == 1}
    fast_ratio = (depth["ViDAR-Imagine-v0 (fast, 1 decoder layer)"]["ms_per_vec_step"]
                  / depth["SynthTown-v0 (ray casts)"]["ms_per_vec_step"])
    assert f"where the fast checkpoint's step costs {fast_ratio:.1f}x" in _readme_row("| Imagined env steps")
    for name, lead in (("bench_env_amd_simd", "on the AMD EPYC "), ("bench_env_amd_simd_run1", "; ")):
        amd = {(n, k): r for n, k, r in json.loads((res / f"{name}.json").read_text())["rows"]}
        im, st = amd[("ViDAR-Imagine-v0", 1)]["ms_per_vec_step"], amd[("SynthTown-v0 (ray casts)", 1)]["ms_per_vec_step"]
        assert f"{lead}{im / st:.1f}x" in _readme_row("| Imagined env steps"), name
        if name == "bench_env_amd_simd":
            assert f"({im:.1f} against {st:.1f} ms a step" in _readme_row("| Imagined env steps")
    per_env = []  # the imagined N = 1 step against the true step's cost per env at N = 8, in the runs that time both
    for name in ("bench_env_amd_simd", "bench_env_amd_simd_run1", "bench_env_amd_pinned", "bench_env_amd_best5"):
        amd = {(n, k): r for n, k, r in json.loads((res / f"{name}.json").read_text())["rows"]}
        per_env.append(amd[("ViDAR-Imagine-v0", 1)]["ms_per_vec_step"] / (amd[("SynthTown-v0 (ray casts)", 8)]["ms_per_vec_step"] / 8))
    assert f"{min(per_env):.1f}-{max(per_env):.1f}x in four runs against the true step" in _readme_row("| Imagined env steps")


def test_readme_counterfactual_and_world_rows_restate_their_result_files():
    """The README's counterfactual row quotes the demo's cd.json (docs/results/counterfactual_v9.json), its clip
    generation row and docs/world.md's speed table quote docs/results/bench_world.json."""
    cf = json.loads((ROOT / "docs" / "results" / "counterfactual_v9.json").read_text())
    row = _readme_row("| Counterfactuals")
    off = [c for k, r in enumerate(cf["cross_mean_cd"]) for j, c in enumerate(r) if j != k]
    assert f"test town {cf['clip']['town_seed']}, clip {cf['clip']['index']}" in row
    assert (f"mean CD {' / '.join(f'{m:.2f}' for m in cf['mean_cd'])} m² vs {min(off):.2f}-{max(off):.2f} m² "
            "against the other branches' truths") in row
    world = json.loads((ROOT / "docs" / "results" / "bench_world.json").read_text())
    clip = next(r for r in world["rows"] if r["what"].startswith("full clip"))
    assert f"{clip['wall_ms']:.0f} ms wall, {clip['cpu_ms']:.0f} ms CPU" in _readme_row("| SynthTown clip generation")
    lines = [ln for ln in load_script("benchmarks/bench_world.py").table(world["rows"], world["setup"]) if ln.startswith("|")]
    page = (ROOT / "docs" / "world.md").read_text(encoding="utf-8").splitlines()
    assert lines and not [ln for ln in lines if ln not in page], "docs/world.md's speed table differs from bench_world.json"


def test_fidelity_page_fine_tune_table_is_the_ablation_scripts_output():
    """docs/fidelity.md's fine-tune table is the one benchmarks/ablate_recipe.py wrote (finetune_current_frame.md)."""
    rows = [ln for ln in (ROOT / "docs" / "results" / "finetune_current_frame.md").read_text().splitlines() if ln.startswith("|")]
    page = (ROOT / "docs" / "fidelity.md").read_text(encoding="utf-8").splitlines()
    assert len(rows) >= 5 and not [ln for ln in rows if ln not in page]


def test_fidelity_page_cd_diagnosis_tables_are_the_scripts_rows():
    """The tables of "Where the simulator CD comes from" are rows that cd_by_range.py, readout_variants.py and
    grid_oracle.py wrote (the first a subset of the summary's rows)."""
    page = (ROOT / "docs" / "fidelity.md").read_text(encoding="utf-8")
    section = page[page.index("## Where the simulator CD comes from"):page.index("### The training rays")]
    rows = [ln for ln in section.splitlines() if ln.startswith("| ") and not ln.startswith("|---")]
    written = set()
    for name in ("cd_by_range", "readout_variants_v4", "grid_oracle"):
        written |= set((ROOT / "docs" / "results" / f"{name}.md").read_text(encoding="utf-8").splitlines())
    assert len(rows) == (1 + 8) + (1 + 8) + (1 + 2) and not [ln for ln in rows if ln not in written]  # headers + rows


def test_docs_state_each_shipped_checkpoints_collision_threshold():
    """docs/envs.md and the README name each shipped checkpoint's collision threshold: the value its file carries."""
    from vidar_world import checkpoints as ck

    envs = (ROOT / "docs" / "envs.md").read_text(encoding="utf-8")
    readme = README.read_text(encoding="utf-8")
    for name, label in (("DEFAULT_CHECKPOINT", "v9 (shipped)"), ("V8_CHECKPOINT", "v8"), ("V7_CHECKPOINT", "v7"), ("V6_CHECKPOINT", "v6"), ("V4_CHECKPOINT", "v4"),
                        ("FAST_CHECKPOINT", "fast")):
        th = ck.load_checkpoint(getattr(ck, name))["model_config"].collision_threshold
        assert f"{label} {th:g}" in envs, (name, th)
        assert f"{label.split()[0]} {th:g}" in readme, (name, th)


def test_envs_page_crash_tables_restate_the_evaluate_files():
    # each cell of the flags' crash table is crash_counts over the recorded peaks, at the run's own threshold; the
    # table by cause sums the runs' found crashes over crash_causes.py's classes of the same clips
    from vidar_world.evaluate import crash_counts

    res = ROOT / "docs" / "results"
    lines = (ROOT / "docs" / "envs.md").read_text().splitlines()
    flags = {"model": (None, 1), "still": ("still", 3), "observed": ("moving", 5)}  # option, first cell of the flag
    runs = {(where, flag): json.loads((res / f"eval_{n}_v9{'' if flag == 'model' else '_' + flag}.json").read_text())
            for where, n in (("48 validation", "val48"), ("16 test", "test16")) for flag in flags}
    for (where, flag), r in runs.items():
        assert r.get("observed_collisions") == flags[flag][0] or (flag == "model" and not r.get("observed_collisions"))
        for mode, label in (("logged", "logged drives"), ("left", "left turns"), ("right", "right turns")):
            row = next(line for line in lines if line.startswith(f"| {where} {label}"))
            cells = [c.strip() for c in row.strip("|").split("|")]
            false_cell, found_cell = cells[flags[flag][1] : flags[flag][1] + 2]
            counts = [crash_counts(r["simulator"][h][f"ViDAR, {mode}"]["collision_peaks"],
                                   r["simulator"][h][f"ViDAR, {mode}"]["true_collisions"], r["collision_threshold"])
                      for h in ("1 s", "3 s")]
            assert false_cell == " / ".join(str(c["false"]) for c in counts), (where, flag, mode)
            assert found_cell == ("-" if mode == "logged" else " / ".join(str(c["true"] - c["missed"]) for c in counts))
    crashes = json.loads((res / "crash_causes_v9_val48.json").read_text())["crashes"]
    for mode, hits in crashes.items():  # the classified crashes are the evaluate files' true ones
        truth = runs[("48 validation", "model")]["simulator"]["1 s"][f"ViDAR, {mode}"]["true_collisions"]
        assert {i for i, _ in hits} == {i for i, t in enumerate(truth) if t}, mode
    for kind, causes, start in (("static", {"static"}, "| 10 static"), ("moving", {"car", "car_side", "car_rear"}, "| 8 moving")):
        row = next(line for line in lines if line.startswith(start))
        cells = [c.strip() for c in row.strip("|").split("|")]
        for k, flag in enumerate(("model", "still", "observed")):
            r = runs[("48 validation", flag)]
            found = [sum(r["simulator"][h][f"ViDAR, {m}"]["collision_peaks"][i] > r["collision_threshold"]
                         for m, hits in crashes.items() for i, cause in hits if cause in causes) for h in ("1 s", "3 s")]
            assert cells[1 + k].strip("*") == " / ".join(map(str, found)), (kind, flag)
        assert start == f"| {sum(cause in causes for hits in crashes.values() for _, cause in hits)} {kind}"
    # where the ego box was when a logged drive ended falsely: the rows crash_causes.py wrote, one per false run of
    # each flag, split and history (the same clips as the evaluate files'), in columns that add up
    false = {n: json.loads((res / f"crash_causes_v9_{n}.json").read_text())["false_logged"] for n in ("val48", "test16")}
    for (where, flag), r in runs.items():
        n = "val48" if where.startswith("48") else "test16"
        for h in ("1 s", "3 s"):
            row = r["simulator"][h]["ViDAR, logged"]
            want = {i for i, (p, t) in enumerate(zip(row["collision_peaks"], row["true_collisions"]))
                    if p > r["collision_threshold"] and not t}
            assert want == {f["clip"] for f in false[n] if f["flag"] == flag and f["history"] == h}, (where, flag, h)
    rows = [f for n in false for f in false[n]]
    for flag, name in (("model", "model's (0.15)"), ("still", '`"still"` (0.3)'), ("observed", "`True` (0.75)")):
        row = next(line.strip() for line in lines if line.strip().startswith(f"| {name} |"))  # a table inside a list item
        cells = [c.strip() for c in row.strip("|").split("|")]
        mine = [f for f in rows if f["flag"] == flag]
        causes = [f["cause"] for f in mine]
        want = [len(mine), len({(f["town"], f["clip"]) for f in mine}), causes.count("a car's box at now - 0 s"),
                causes.count("static in the box grown by 1 m"), causes.count("nothing near")]
        assert cells[1:6] == [str(n) for n in want] and sum(want[2:]) == want[0], (flag, cells, want)
        th = float(name.split("(")[1].rstrip(")"))
        assert all(r["collision_threshold"] == th for (where, f), r in runs.items() if f == flag)
