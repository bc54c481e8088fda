"""The tests run the code of this checkout, not an installed copy (issue 11): in this process
and in the processes they start."""

import subprocess
import sys
from pathlib import Path

import hal
import rtctl

CHECKOUT = Path(__file__).resolve().parents[1]


def test_the_tests_import_the_checkout():
    assert Path(rtctl.__file__).resolve() == CHECKOUT / "rtctl" / "__init__.py"
    assert Path(hal.__file__).resolve() == CHECKOUT / "hal" / "__init__.py"


def test_a_started_process_imports_the_checkout_from_anywhere(tmp_path):
    out = subprocess.run([sys.executable, "-c", "import rtctl, hal; print(rtctl.__file__); print(hal.__file__)"],
                         cwd=tmp_path, capture_output=True, text=True, check=True).stdout.split()
    assert [Path(p).resolve() for p in out] == [CHECKOUT / "rtctl" / "__init__.py", CHECKOUT / "hal" / "__init__.py"]


def test_the_shipped_configs_come_from_the_checkout():
    from rtctl.experiment import default_paths

    rig, exp = default_paths()
    assert rig.resolve() == CHECKOUT / "config" / "sim.yaml" and exp.resolve() == CHECKOUT / "config" / "experiments" / "default.yaml"


# --------------------------------------------------------------------------- README and docs/
import re  # noqa: E402

PAGES = [CHECKOUT / "README.md", *sorted((CHECKOUT / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _prose(page: Path) -> list[tuple[int, str]]:
    """The page's lines outside fenced code blocks, numbered (a link in a code block is an example)."""
    out, fenced = [], False
    for i, line in enumerate(page.read_text().splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif not fenced:
            out.append((i, line))
    return out


def anchors(page: Path) -> set[str]:
    """The #anchors GitHub gives a page's headings: lower case, punctuation dropped, spaces to
    hyphens, a repeated heading numbered -1, -2, ..."""
    seen: dict[str, int] = {}
    for _, line in _prose(page):
        m = re.match(r"#{1,6} (.+)", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            if n:
                seen[f"{slug}-{n}"] = 1
    return set(seen)


def broken_links(page: Path) -> list[str]:
    """Every relative link and #anchor of a page that does not resolve: 'target (line)'."""
    bad = []
    for i, line in _prose(page):
        for target in LINK.findall(line):
            if re.match(r"[a-z]+:", target):              # https:, mailto:: not the checkout's
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists() or CHECKOUT not in dest.parents:
                bad.append(f"{target} (line {i}: no such file)")
            elif anchor and (dest.suffix != ".md" or anchor not in anchors(dest)):
                bad.append(f"{target} (line {i}: no such heading)")
    return bad


def test_every_link_in_readme_and_docs_resolves():
    """README.md and every docs/*.md: each relative link names a file of the checkout and each
    #anchor a heading of its page (guards the README split into docs/: a moved section, a
    renamed heading or a moved image shows here, not as a 404 on the forge)."""
    assert len(PAGES) > 1
    bad = {p.relative_to(CHECKOUT).as_posix(): broken_links(p) for p in PAGES}
    assert not {k: v for k, v in bad.items() if v}, bad


def test_the_link_check_sees_a_broken_link_and_anchor(tmp_path, monkeypatch):
    """The checker itself: a missing file, a missing heading and a good link of each kind."""
    monkeypatch.setattr(sys.modules[__name__], "CHECKOUT", tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.png").write_bytes(b"png")
    (tmp_path / "docs" / "b.md").write_text("# The paper's figures\n\n## Is it on time?\n")
    page = tmp_path / "README.md"
    page.write_text("# Top\n\n[ok](docs/b.md#the-papers-figures) ![img](docs/a.png) [self](#top)\n"
                    "[gone](docs/c.md) [no heading](docs/b.md#nope) [x](https://example.org/#z)\n"
                    "```\n[in code](nowhere.md)\n```\n[on time](docs/b.md#is-it-on-time) [bad](#bottom)\n")
    assert broken_links(page) == ["docs/c.md (line 4: no such file)", "docs/b.md#nope (line 4: no such heading)",
                                  "#bottom (line 8: no such heading)"]


def test_readme_is_a_users_page_with_the_set_up_commands_first():
    """README stays a page a user reads (issue 25: under ~500 lines, the narratives in docs/),
    it opens with the two set-up commands, and CI runs its test command verbatim."""
    text = (CHECKOUT / "README.md").read_text()
    assert len(text.splitlines()) <= 500
    first = text.split("```", 2)[1].strip().splitlines()
    assert first == ["pip install . && rtctl run --sim", "pip install '.[test]' && pytest"]
    assert "pip install '.[test]' && pytest\n" in (CHECKOUT / ".ci" / "run").read_text()


def test_every_package_of_the_checkout_is_installed_by_pyproject():
    """``pip install .`` installs only the packages pyproject.toml lists: a package of rtctl/ or
    hal/ left out of the list works from the checkout (the tests put it first on the path) and
    is missing on a user's machine (rtctl.platform was: ``rtctl platform`` failed once installed)."""
    import tomllib

    root = Path(rtctl.__file__).resolve().parent.parent
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(root).parts) for top in ("rtctl", "hal")
             for p in (root / top).rglob("__init__.py")}
    assert found <= listed, f"packages not in pyproject.toml's list: {sorted(found - listed)}"
