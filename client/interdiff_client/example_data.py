"""Fetch the example data the README and the viewer use, for users without ``shared/data``.

    interdiff fetch-examples --to data/omomo          # from the public source
    interdiff fetch-examples --to data/omomo --source /path/to/a/copy

The files are OMOMO motions as processed by InterAct, from the public repository
``Sirui-Xu/InterMimic`` (folder ``InterAct/OMOMO``), licensed CC BY-NC-SA 4.0: research and
non-commercial use only. Each file is checked against its SHA-256 below (taken from the copy
this project was built on), so a changed or partial download is refused, never used. The
source's layout is the one of that folder as the project received it (``sequences/``,
``objects/<name>/``); if the upstream repository moves its files, pass ``--source`` (a
URL or a folder) pointing at wherever they now are.
"""

from __future__ import annotations

import hashlib
import shutil
import urllib.request
from pathlib import Path

SOURCE = "https://raw.githubusercontent.com/Sirui-Xu/InterMimic/main/InterAct/OMOMO"
LICENCE = "CC BY-NC-SA 4.0 (InterAct / OMOMO): research and non-commercial use only"
# Relative path -> SHA-256: a take of carrying the large box, one of moving the wooden chair,
# their objects' meshes and surface points, and the humanoid whose body order the takes use.
FILES = {
    "sequences/sub8_largebox_000.pt":
        "9a10b5aac36b79af5a7371ef4aaaf6ca8577fce6bfb1bf08190c2c8d07e0d945",
    "sequences/sub2_woodchair_000.pt":
        "0251695d67771e84973bed18995b416bafe5ca8332008439501ddf3f6eb5ef00",
    "objects/largebox/largebox.obj":
        "dbcc11281f62e9226f49165252375080d2e490e5a3f0ab6ba917acbd8f7abc1c",
    "objects/largebox/sample_points.npy":
        "1ecb378b3fd131c84a8160a510c76cd317443f4eaba56d6b2447cbd50d302467",
    "objects/woodchair/woodchair.obj":
        "734847bd49d0c015459b2b74e5256650e6660e077dfadfa3bfff622949f34403",
    "objects/woodchair/sample_points.npy":
        "d96ab94c90ca283b6c7343f7af7a62648efff0b221b5c22329996d8c2ddba18d",
    "humanoid.xml": "b42bb496dadeb4a4abe67f9403c3e01e2243bea59b2b39aae3a9c4215a1e6193",
}


class FetchError(RuntimeError):
    pass


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _copy(source: str, rel: str, dest: Path, timeout: float) -> None:
    if "://" in source:
        url = f"{source.rstrip('/')}/{rel}"
        try:
            with urllib.request.urlopen(url, timeout=timeout) as r, dest.open("wb") as f:
                shutil.copyfileobj(r, f)
        except OSError as e:
            raise FetchError(f"{url}: {e}") from None
    else:
        src = Path(source) / rel
        if not src.is_file():
            raise FetchError(f"{src}: no such file in the source folder")
        shutil.copyfile(src, dest)


def fetch(to: str | Path, source: str = SOURCE, timeout: float = 60.0) -> list[Path]:
    """Copy or download every file of ``FILES`` under ``to`` (kept when already there and
    intact); each is verified by its SHA-256 before it takes its name. Returns the paths."""
    root = Path(to)
    out = []
    for rel, digest in FILES.items():
        dest = root / rel
        if dest.is_file() and _sha256(dest) == digest:
            out.append(dest)
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(dest.name + ".part")
        _copy(source, rel, part, timeout)
        got = _sha256(part)
        if got != digest:
            part.unlink()
            raise FetchError(f"{rel}: SHA-256 {got} is not the expected {digest}; the "
                             "source holds a different file (refused)")
        part.replace(dest)
        out.append(dest)
    (root / "LICENCE.txt").write_text(f"Source: {source}\nLicence: {LICENCE}\n")
    return out
