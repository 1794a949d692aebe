"""Check that the real ``lerobot`` library (0.6.x) loads what ``collabvla.data.lerobot_writer`` writes.

Run with the project's venv: ``.venv/bin/python scripts/check_lerobot_compat.py``. It

1. writes small synthetic datasets (frames as MP4 and as PNG in the parquet, and each again with a second,
   wrist camera: ``observation.images.wrist``) plus the expected arrays, with our writer;
2. makes sure a separate throwaway venv with ``lerobot[dataset]==0.6.1`` exists (default
   ``/work/lerobot_venv``; created when missing - lerobot 0.6 needs Python >= 3.12 and its own torch and
   torchvision, which must never enter the project's venv);
3. runs this script inside that venv (``--inner``), offline (``HF_HUB_OFFLINE=1``), which opens each dataset
   as ``LeRobotDataset(repo_id, root=DIR)``, reads every frame through each video backend that loads here
   (torchcodec needs the system's FFmpeg libraries; pyav always), and compares frames, actions,
   proprioception, the string columns and the task with what was written.

Prints one line per check and ``N passed, N failed``; exits 0 only if every check passed. ``--dataset DIR``
checks an existing dataset instead (loading and decoding only).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

LEROBOT_REQUIREMENT = "lerobot[dataset]==0.6.1"
DEFAULT_VENV = Path(os.environ.get("COLLABVLA_LEROBOT_VENV", "/work/lerobot_venv"))
PYTHON_CANDIDATES = ("python3.13", "python3.12")


# -- outer: the project's venv ----------------------------------------------------------------------------
def write_samples(out: Path) -> list[Path]:
    """Four datasets (mp4, png; each with one camera and with a wrist camera too) of three synthetic episodes,
    with ``expected.npz`` beside each."""
    import numpy as np

    from collabvla.data.lerobot_writer import LeRobotWriter, WriterConfig
    from collabvla.data.synthetic import make_record

    roots = []
    for image_format, wrist in (("mp4", False), ("png", False), ("mp4", True), ("png", True)):
        name = f"collabvla_{image_format}{'_wrist' if wrist else ''}"
        root = out / name
        writer = LeRobotWriter(root, WriterConfig(image_format=image_format))
        records = [
            make_record(seed=i, length=15 + 3 * i, image_size=64, instruction=f"task {i % 2}", wrist_camera=wrist)
            for i in range(3)
        ]
        for r in records:
            writer.add_episode(r)
        cameras = {"observation.images.front": [s.image for r in records for s in r.steps]}
        if wrist:
            cameras["observation.images.wrist"] = [s.wrist_image for r in records for s in r.steps]
        np.savez(
            out / f"{name}.expected.npz",
            **{f"frames/{key}": np.stack(frames) for key, frames in cameras.items()},
            action=np.concatenate([np.stack([s.action for s in r.steps]) for r in records]),
            state=np.concatenate([np.stack([s.proprio for s in r.steps]) for r in records]),
            plan=np.array([s.plan for r in records for s in r.steps]),
            question=np.array([s.question or "" for r in records for s in r.steps]),
            task=np.array([r.instruction for r in records for _ in r.steps]),
        )
        roots.append(root)
    return roots


def pyenv_pythons() -> list[str]:
    """The interpreters pyenv has installed, oldest first (its ``python3.12`` shim runs only a selected one)."""
    root = Path(os.environ.get("PYENV_ROOT") or Path.home() / ".pyenv")
    found = [(tuple(int(x) for x in p.name.split(".") if x.isdigit()), p) for p in root.glob("versions/3.*")]
    return [str(p / "bin" / "python3") for _, p in sorted(found) if (p / "bin" / "python3").is_file()]


def find_python() -> str:
    for name in (*PYTHON_CANDIDATES, *pyenv_pythons()):
        path = shutil.which(name) or (name if os.path.isfile(name) else None)
        if path:
            version = subprocess.run(
                [path, "-c", "import sys; print(sys.version_info >= (3, 12))"], capture_output=True, text=True
            )
            if version.stdout.strip() == "True":
                return path
    raise SystemExit("no Python >= 3.12 found (lerobot 0.6 requires it); pass --python")


def ensure_venv(venv: Path, python: str | None) -> Path:
    exe = venv / "bin" / "python"
    probe = [
        str(exe),
        "-c",
        "import lerobot.datasets.lerobot_dataset, importlib.metadata as m; print(m.version('lerobot'))",
    ]
    if exe.exists() and subprocess.run(probe, capture_output=True).returncode == 0:
        return exe
    print(f"creating {venv} with {LEROBOT_REQUIREMENT} (several GB, a few minutes)", flush=True)
    subprocess.run([python or find_python(), "-m", "venv", str(venv)], check=True)
    subprocess.run(
        [str(exe), "-m", "pip", "install", "-q", "--disable-pip-version-check", LEROBOT_REQUIREMENT],
        check=True,
    )
    subprocess.run(probe, check=True)
    return exe


def outer(args: argparse.Namespace) -> int:
    exe = ensure_venv(args.venv, args.python)
    with tempfile.TemporaryDirectory(prefix="lerobot_compat_") as tmp:
        roots = [args.dataset] if args.dataset else write_samples(Path(tmp))
        env = dict(
            os.environ,
            HF_HUB_OFFLINE="1",
            HF_DATASETS_OFFLINE="1",
            HF_HOME=str(Path(tmp) / "hf_home"),
            PYTHONPATH="",
        )
        cmd = [str(exe), __file__, "--inner", *map(str, roots)]
        return subprocess.run(cmd, env=env).returncode


# -- inner: the lerobot venv ------------------------------------------------------------------------------
def inner(roots: list[Path]) -> int:
    import importlib.metadata

    import numpy as np
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    print(f"lerobot {importlib.metadata.version('lerobot')}, torch {torch.__version__}", flush=True)
    backends = ["pyav"]
    try:
        import torchcodec.decoders  # noqa: F401  (loads the FFmpeg libraries)

        backends.insert(0, "torchcodec")
    except (ImportError, OSError, RuntimeError) as exc:
        print(f"SKIP torchcodec backend: cannot load ({str(exc).splitlines()[0][:120]})")
    passed = failed = 0

    def report(ok: bool, what: str) -> None:
        nonlocal passed, failed
        passed, failed = passed + ok, failed + (not ok)
        print(("PASS " if ok else "FAIL ") + what, flush=True)

    for root in roots:
        expected_path = root.parent / f"{root.name}.expected.npz"
        expected = np.load(expected_path) if expected_path.exists() else None
        for backend in backends:
            label = f"{root.name} [{backend}]"
            try:
                ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend=backend)
                cams = ds.meta.camera_keys
                frames = {k: [] for k in cams}
                actions, states, plans, questions, tasks = [], [], [], [], []
                for i in range(len(ds)):
                    item = ds[i]
                    for k in cams:
                        frames[k].append((item[k].permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8))
                    actions.append(item["action"].numpy())
                    states.append(item["observation.state"].numpy())
                    plans.append(item.get("plan"))
                    questions.append(item.get("question"))
                    tasks.append(item["task"])
            except Exception as exc:  # report any lerobot failure as a failed check, with its message
                report(False, f"{label}: LeRobotDataset failed: {type(exc).__name__}: {exc}")
                continue
            report(
                len(ds) == ds.meta.total_frames and ds.num_episodes == ds.meta.total_episodes,
                f"{label}: loads offline, {ds.num_episodes} episodes, {len(ds)} frames, cameras {cams}",
            )
            if expected is None:
                report(all(len(v) == len(ds) for v in frames.values()), f"{label}: decoded every frame")
                continue
            want_cams = sorted(k[len("frames/") :] for k in expected.files if k.startswith("frames/"))
            report(sorted(cams) == want_cams, f"{label}: cameras {cams}, written {want_cams}")
            for cam in want_cams:
                got, want = np.stack(frames.get(cam) or [np.zeros(0)]), expected[f"frames/{cam}"]
                diff = int(np.abs(got.astype(int) - want.astype(int)).max()) if got.shape == want.shape else -1
                report(
                    got.shape == want.shape and diff <= 1,
                    f"{label}: every {cam} frame decodes, max abs pixel difference {diff} (<= 1 from float rounding)",
                )
            report(np.array_equal(np.stack(actions), expected["action"]), f"{label}: actions exact")
            report(np.array_equal(np.stack(states), expected["state"]), f"{label}: proprio exact")
            report(
                plans == expected["plan"].tolist() and questions == expected["question"].tolist(),
                f"{label}: plan and question string columns",
            )
            report(tasks == expected["task"].tolist(), f"{label}: task strings")
            stats_ok = ds.meta.stats is not None and "action" in ds.meta.stats
            report(stats_ok, f"{label}: stats.json loaded: {sorted(ds.meta.stats) if stats_ok else None}")
    print(f"{passed} passed, {failed} failed")
    return 0 if failed == 0 and passed > 0 else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--venv", type=Path, default=DEFAULT_VENV, help="the throwaway lerobot venv")
    parser.add_argument("--python", help="a Python >= 3.12 to create the venv with")
    parser.add_argument("--dataset", type=Path, help="check this dataset instead of fresh synthetic ones")
    parser.add_argument("--inner", nargs="+", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    return inner(args.inner) if args.inner else outer(args)


if __name__ == "__main__":
    sys.exit(main())
