"""The built wheel is complete: installed into a fresh virtual environment, away from the checkout, it carries
every data file of the tree, and `sedino eval seg --dataset sim` and `sedino tags` run from it.

How the environment is made, and why (fast, offline, and never able to see the checkout):
- the wheel is built with `pip wheel --no-deps --no-build-isolation --no-index` from a copy of the project
  file, the README and the packages' files that git knows (tracked, and untracked but not ignored), so
  nothing is written into the checkout and no network is needed; the build uses this environment's
  setuptools (a test dependency for that reason);
- `python -m venv --without-pip` makes the environment in a fraction of a second; this environment's pip
  installs the wheel into it (`pip --python`: a real install, with its `sedino` script and RECORD) BEFORE
  the dependencies are made visible, so pip cannot mistake this environment's editable install for the
  package and skip or uninstall anything;
- the dependencies (jax, flax, transformers ...) are then reused from this environment's site-packages,
  named in a .pth file of the new one. A .pth line only appends a folder to sys.path: the .pth files inside
  that folder, among them the editable install's finder that maps `sedino_jax` to the checkout, are not
  run, so the imports come from the wheel (checked: no module file under the checkout);
- the commands run with PYTHONPATH removed and a temporary working directory.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("sedino_jax", "eval", "train", "weights_conversion")
INSTRUCTION = "pick up the red bowl and put it on the plate"


def _tree_files() -> list[str]:
    """What the wheel is built from, relative to REPO: the project file, the README and the packages' files
    that git tracks or would track (not ignored); without git (a copy of the tree), every file there but
    bytecode."""
    roots = ("pyproject.toml", "README.md", *PACKAGES)
    if (REPO / ".git").exists():
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard", "--",
                              *roots], cwd=REPO, capture_output=True, check=True).stdout.decode()
        names = out.split("\0")
    else:
        names = [*roots[:2], *(str(p.relative_to(REPO)) for root in PACKAGES for p in (REPO / root).rglob("*")
                               if "__pycache__" not in p.parts and p.suffix != ".pyc")]
    return sorted(name for name in names if name and (REPO / name).is_file())


def _build_wheel(work: Path) -> Path:
    source = work / "source"
    for name in _tree_files():
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, source / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                    "-q", "-w", str(work / "dist"), str(source)], check=True, capture_output=True, text=True)
    (wheel,) = (work / "dist").glob("sedino_jax-*.whl")
    return wheel


def _fresh_venv(work: Path, wheel: Path) -> Path:
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps",
                    "--no-index", str(wheel)], check=True, capture_output=True, text=True)
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (Path(purelib) / "_sedino_test_dependencies.pth").write_text("\n".join(sorted(ours)) + "\n")
    return venv


@pytest.mark.slow
def test_the_wheel_installs_and_runs_away_from_the_checkout(tmp_path):
    from tiny_towers import hf_towers

    from sedino_jax.encoder.tags import extract_tags
    from sedino_jax.towers.prompts import load_class_names

    wheel = _build_wheel(tmp_path)
    # every file beside the modules that the tree holds (class names, vocabulary, task files, notices)
    names = set(zipfile.ZipFile(wheel).namelist())
    data = [f for f in _tree_files() if f.split("/")[0] in PACKAGES and not f.endswith(".py")]
    assert "eval/classnames/voc21.txt" in data and "sedino_jax/assets/bpe_simple_vocab_16e6.txt.gz" in data
    assert sorted(set(data) - names) == []

    venv = _fresh_venv(tmp_path, wheel)
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(JAX_PLATFORMS="cpu", SEDINO_HOME=str(tmp_path / "home"))
    run = lambda *argv: subprocess.run([*map(str, argv)], cwd=cwd, env=env, capture_output=True,  # noqa: E731
                                       text=True, timeout=600)

    probe = run(venv / "bin" / "python", "-c",
                "import json, eval, eval.datasets as d, sedino_jax, train, weights_conversion as w; "
                "print(json.dumps({'files': [m.__file__ for m in (sedino_jax, eval, train, w)], "
                "'classes': {n: d.dataset_class_names(n) for n in d.DATASETS}}))")
    assert probe.returncode == 0, probe.stderr[-3000:]
    found = json.loads(probe.stdout)
    for file in found["files"]:
        assert Path(file).resolve().is_relative_to(venv.resolve()), file
        assert not Path(file).resolve().is_relative_to(REPO)
    for name, classes in found["classes"].items():  # every benchmark's names, as the checkout's files say
        assert classes == load_class_names(REPO / "eval" / "classnames" / f"{name}.txt"), name

    tags = run(venv / "bin" / "sedino", "tags", INSTRUCTION)
    assert tags.returncode == 0, tags.stderr[-3000:]
    assert tags.stdout.strip() == " | ".join(extract_tags(INSTRUCTION)) and "bowl" in tags.stdout

    # the cheapest evaluation: MaskCLIP (CLIP alone) on one 32-pixel render, the tokenizer's vocabulary and
    # the sim class names read from the installed package
    hf_towers(tmp_path / "towers")
    out = tmp_path / "sim.json"
    seg = run(venv / "bin" / "sedino", "eval", "seg", "--dataset", "sim", "--method", "maskclip",
              "--clip", tmp_path / "towers" / "hf_clip", "--size", 32, "--sim-count", 1, "--sim-size", 32,
              "--batch", 1, "--json", out)
    assert seg.returncode == 0, seg.stderr[-3000:]
    result = json.loads(out.read_text())  # one method: one object
    sim_names = [names[0] for names in load_class_names(REPO / "eval" / "classnames" / "sim.txt")]
    assert result["dataset"] == "sim" and result["method"] == "maskclip" and result["images"] == 1
    assert list(result["per_class"]) == sim_names
    assert 0 <= result["aAcc"] <= 100
