"""tools.bench.versus: the base revision is unpacked once, and a child process measures the dmpc of the tree it is
given (not the installed one)."""

import subprocess

from tools.bench import versus


def test_a_child_runs_the_dmpc_of_the_tree_it_is_given(tmp_path):
    tree = tmp_path / "tree"
    (tree / "dmpc").mkdir(parents=True)
    (tree / "dmpc" / "__init__.py").write_text("")
    (tree / "dmpc" / "problem.py").write_text("raise ImportError('the tree under test')\n")
    try:
        versus.child(tree, "agent", 2, 20, 1.0)
    except RuntimeError as err:
        assert "the tree under test" in str(err)
    else:
        raise AssertionError("the child imported another dmpc than its tree's")


def test_the_base_is_unpacked_once_and_measured_like_today():
    head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=versus.ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    base = versus.base_tree("HEAD")
    assert base.name == head and (base / "dmpc" / "problem.py").exists()
    stamp = (base / "dmpc" / "problem.py").stat().st_mtime_ns
    assert versus.base_tree("HEAD") == base and (base / "dmpc" / "problem.py").stat().st_mtime_ns == stamp
    before, after = versus.pairs(base, "agent", 2, 20, 1.0, 1)
    assert before["cpu_us"] > 0 and after["cpu_us"] > 0 and after["cpu_us_ratio"] > 0
    assert before["native_us"] <= before["cpu_us"]
