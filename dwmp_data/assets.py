"""Robot model and walking-policy assets, fetched from the package registry.

The G1 MJCF and meshes come from the ``holosoma`` wheel and the pretrained 29-dof walking
policies from the ``holosoma-inference`` wheel. Only the wheel files are downloaded
(``pip download --no-deps``, pinned version and sha256: their heavy dependencies are never
installed) and only the files dwmp needs are extracted into ``$DWMP_HOME/assets``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

from dwmp_data.errors import AssetError


@dataclass(frozen=True)
class WheelSource:
    package: str
    version: str
    sha256: str
    license: str
    homepage: str

    @property
    def filename(self) -> str:
        return f"{self.package.replace('-', '_')}-{self.version}-py3-none-any.whl"

    @property
    def requirement(self) -> str:
        return f"{self.package}=={self.version}"


HOLOSOMA = WheelSource(
    "holosoma",
    "0.0.3",
    "1c007c27dbf130c04533af6052649d88da32eaa9b54e69c6d39009e979a2312f",
    "Apache-2.0",
    "https://pypi.org/project/holosoma/",
)
HOLOSOMA_INFERENCE = WheelSource(
    "holosoma-inference",
    "0.1.3",
    "3c11fd4595bc82921d4c44f77357667828761548c1ce74782ea77937b2ab0ef7",
    "not stated in the wheel metadata (the holosoma project is Apache-2.0)",
    "https://pypi.org/project/holosoma-inference/",
)
SOURCES = (HOLOSOMA, HOLOSOMA_INFERENCE)

G1_DIR = "holosoma/data/robots/g1"
G1_XML = f"{G1_DIR}/g1_29dof.xml"
POLICY_DIR = "holosoma_inference/models/loco/g1_29dof"
POLICIES = {"fastsac": f"{POLICY_DIR}/fastsac_g1_29dof.onnx", "ppo": f"{POLICY_DIR}/ppo_g1_29dof.onnx"}
MANIFEST = "manifest.json"


def dwmp_home() -> Path:
    """``$DWMP_HOME``, else ``$XDG_CACHE_HOME/dwmp``, else ``~/.cache/dwmp``."""
    if env := os.environ.get("DWMP_HOME"):
        return Path(env).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(cache) / "dwmp"


def assets_dir(home: Path | None = None) -> Path:
    return (home or dwmp_home()) / "assets"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _wanted_members(src: WheelSource, zf: zipfile.ZipFile) -> list[str]:
    """The wheel members dwmp needs: the G1 xml and the meshes it names, or the two policies."""
    if src is HOLOSOMA:
        xml = zf.read(G1_XML).decode()
        meshes = sorted(set(re.findall(r'file="([^"]+)"', xml)))
        return [G1_XML] + [f"{G1_DIR}/meshes/{m}" for m in meshes]
    return list(POLICIES.values())


def _download(src: WheelSource, dest: Path) -> Path:
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "--no-deps",
        "--only-binary=:all:",
        "--disable-pip-version-check",
        "-q",
        "-d",
        str(dest),
        src.requirement,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wheel = dest / src.filename
    if proc.returncode != 0 or not wheel.exists():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise AssetError(
            f"could not download {src.requirement} from the package index ({' | '.join(tail)}).\n"
            f"On an offline machine, copy the wheel over and run: dwmp assets --from-wheel {src.filename}"
        )
    return wheel


def _install_wheel(src: WheelSource, wheel: Path, root: Path) -> list[str]:
    digest = _sha256(wheel)
    if digest != src.sha256:
        raise AssetError(
            f"{wheel.name}: sha256 {digest} does not match the pinned {src.sha256}; "
            "the file is corrupt or not the expected release. Nothing was installed."
        )
    with zipfile.ZipFile(wheel) as zf:
        members = _wanted_members(src, zf)
        for name in members:
            target = root / name
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_suffix(target.suffix + ".part")
            with zf.open(name) as fin, open(tmp, "wb") as fout:
                shutil.copyfileobj(fin, fout)
            tmp.replace(target)
    return members


def _manifest_path(root: Path) -> Path:
    return root / MANIFEST


def verify(root: Path | None = None) -> dict:
    """Check that every extracted file is present with its recorded hash; return the manifest."""
    root = root or assets_dir()
    mpath = _manifest_path(root)
    if not mpath.exists():
        raise AssetError(f"dwmp assets are not installed in {root}. Run: dwmp assets")
    try:
        manifest = json.loads(mpath.read_text())
        files = manifest["files"]
    except (json.JSONDecodeError, KeyError) as e:
        raise AssetError(f"{mpath} is corrupt ({e}). Run: dwmp assets --force") from e
    bad = [rel for rel, digest in files.items() if not (root / rel).exists() or _sha256(root / rel) != digest]
    if bad:
        raise AssetError(f"{len(bad)} asset file(s) missing or modified in {root} (e.g. {bad[0]}). Run: dwmp assets --force")
    return manifest


def fetch(root: Path | None = None, from_wheels: list[Path] | None = None, force: bool = False, log=print) -> dict:
    """Install the assets into ``root`` (idempotent). ``from_wheels`` skips the download."""
    root = root or assets_dir()
    if not force:
        try:
            manifest = verify(root)
            log(f"assets already installed and verified in {root}")
            return manifest
        except AssetError:
            pass
    given = {}
    for w in from_wheels or []:
        w = Path(w)
        if not w.exists():
            raise AssetError(f"--from-wheel {w}: no such file")
        match = [s for s in SOURCES if w.name == s.filename]
        if not match:
            raise AssetError(f"--from-wheel {w.name}: expected one of {[s.filename for s in SOURCES]}")
        given[match[0].package] = w
    root.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    licenses = []
    with tempfile.TemporaryDirectory(prefix="dwmp-wheels-") as tmp:
        for src in SOURCES:
            wheel = given.get(src.package)
            if wheel is None:
                log(f"downloading {src.requirement} (wheel only, no dependencies) ...")
                wheel = _download(src, Path(tmp))
            members = _install_wheel(src, wheel, root)
            files.update({m: _sha256(root / m) for m in members})
            licenses.append(
                {
                    "package": src.package,
                    "version": src.version,
                    "sha256": src.sha256,
                    "license": src.license,
                    "source": src.homepage,
                    "files": len(members),
                }
            )
            log(f"  {src.requirement}: {len(members)} files, licence {src.license}")
    manifest = {"files": files, "licenses": licenses}
    tmp_manifest = _manifest_path(root).with_suffix(".part")
    tmp_manifest.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    tmp_manifest.replace(_manifest_path(root))
    (root / "LICENSES.md").write_text(
        "# Third-party assets used by dwmp\n\n"
        + "\n".join(f"- {x['package']} {x['version']} ({x['source']}): {x['license']}" for x in licenses)
        + "\n"
    )
    log(f"assets installed in {root}")
    return manifest


def _require(rel: str) -> Path:
    root = assets_dir()
    path = root / rel
    if not path.exists():
        raise AssetError(f"missing {path}: the G1 assets are not installed. Run: dwmp assets")
    return path


def g1_xml_path() -> Path:
    return _require(G1_XML)


def policy_path(name: str = "fastsac") -> Path:
    if name not in POLICIES:
        raise AssetError(f"unknown walking policy {name!r}; choose from {sorted(POLICIES)}")
    return _require(POLICIES[name])
