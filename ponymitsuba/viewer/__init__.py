"""A browser viewer of exported .glb motions: three.js, shipped in the package, no network at view time.

`write_viewer(glbs, path)` writes an HTML page (default DIR/viewer.html) and, beside it, `viewer_files/` with
the bundled script (three.js + GLTFLoader + OrbitControls + the viewer, `static/ponymitsuba-viewer.min.js`,
built by scripts/build_viewer.sh) and three.js's licence. The page shows one GLB at a time (a menu picks it
when there are several), plays its animations and has a menu to pick the motion, play / pause and a time
slider; the mouse orbits (OrbitControls). `viewer_snippet` is the same viewer as a fragment to put in another
page (a report).

The URL hash sets the state: `viewer.html#model=0&motion=1&t=0.4` shows model 0, motion 1, paused at 0.4 s.
Browsers refuse to load files from a page opened as file://, so serve the folder (``python -m http.server``)
or write the page with ``embed=True`` (each GLB inlined as a data: URL, the script inlined: one file).
"""

from __future__ import annotations

import base64
import html
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from urllib.parse import quote

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_bytes_atomic, write_text_atomic

__all__ = ["STATIC", "SCRIPT", "viewer_page", "viewer_snippet", "write_viewer"]

STATIC = Path(__file__).with_name("static")
SCRIPT = "ponymitsuba-viewer.min.js"
_FILES = (SCRIPT, "LICENSE.three.txt")
_STYLE = """
.pony-viewer { font: 14px sans-serif; display: flex; flex-direction: column; height: 100%; }
.pony-bar { display: flex; gap: 0.8em; align-items: center; padding: 4px 8px; background: #eef1f4; flex-wrap: wrap; }
.pony-bar input[type=range] { flex: 1; min-width: 120px; }
.pony-view { flex: 1; min-height: 240px; position: relative; }
.pony-view canvas { display: block; }
"""


def _models(glbs: Mapping[str, str | os.PathLike] | Sequence[str | os.PathLike]) -> list[tuple[str, Path]]:
    items = list(glbs.items()) if isinstance(glbs, Mapping) else [(Path(p).stem, p) for p in glbs]
    if not items:
        raise InputError("the viewer needs at least one .glb")
    out = []
    for name, p in items:
        p = Path(p)
        if not p.is_file():
            raise InputError("no such .glb file", p)
        out.append((str(name), p))
    return out


def viewer_snippet(models: Sequence[tuple[str, str]], script: str | None = None, element_id: str = "pony-viewer",
                   height: str = "480px") -> str:
    """An HTML fragment: the viewer in a <div> of `height`, for (name, URL) `models`.

    script: the URL of ponymitsuba-viewer.min.js, or None to inline it (a page that needs no other file)."""
    config = json.dumps({"models": [{"name": n, "url": u} for n, u in models], "autoplay": True})
    if script is None:
        loader = "<script>" + (STATIC / SCRIPT).read_text(encoding="utf-8").replace("</script", "<\\/script") + "</script>"
    else:
        loader = f'<script src="{html.escape(script)}"></script>'
    eid = html.escape(element_id)
    return (f"<style>{_STYLE}</style>\n<div id=\"{eid}\" style=\"height:{html.escape(height)}\"></div>\n{loader}\n"
            f"<script>PonyViewer.start(document.getElementById({json.dumps(element_id)}), "
            f"{config.replace('</', '<' + chr(92) + '/')});</script>\n")


def viewer_page(models: Sequence[tuple[str, str]], script: str | None = None, title: str = "ponymitsuba motions") -> str:
    """A whole HTML page with the viewer filling the window (see `viewer_snippet`)."""
    body = viewer_snippet(models, script, height="100vh")
    return (f"<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{html.escape(title)}</title>\n"
            "<style>html, body { margin: 0; height: 100%; overflow: hidden; }</style>\n</head>\n<body>\n"
            f"{body}</body>\n</html>\n")


def write_viewer(glbs: Mapping[str, str | os.PathLike] | Sequence[str | os.PathLike], path: str | os.PathLike, *,
                 embed: bool = False, title: str = "ponymitsuba motions") -> Path:
    """Write the viewer page of `glbs` ({name: file} or files, named by their stems) to `path` (a .html file, or a
    folder: FOLDER/viewer.html); returns the page's path.

    embed False: the page loads the GLBs by their paths relative to it and the script from viewer_files/ beside it
    (copied there); serve the folder over http. embed True: one self-contained file (GLBs and script inlined)."""
    models = _models(glbs)
    page = Path(path)
    if page.suffix.lower() not in (".html", ".htm"):
        page = page / "viewer.html"
    page.parent.mkdir(parents=True, exist_ok=True)
    if embed:
        urls = [(n, "data:model/gltf-binary;base64," + base64.b64encode(p.read_bytes()).decode("ascii")) for n, p in models]
        text = viewer_page(urls, None, title)
    else:
        files = page.parent / "viewer_files"
        files.mkdir(exist_ok=True)
        for name in _FILES:
            target = files / name
            if not target.is_file() or target.stat().st_size != (STATIC / name).stat().st_size:
                write_bytes_atomic(target, (STATIC / name).read_bytes())
        urls = [(n, quote(Path(os.path.relpath(p.resolve(), page.parent.resolve())).as_posix())) for n, p in models]
        text = viewer_page(urls, f"viewer_files/{SCRIPT}", title)
    write_text_atomic(page, text)
    return page
