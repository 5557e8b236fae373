"""The live page's assets: served by the planner itself (offline), and the vendored three.js is the
release its README names, byte for byte."""

from __future__ import annotations

import hashlib
import re
from importlib import resources

from tests.planner.test_app import build


def test_the_page_and_its_scripts_are_served_by_the_planner() -> None:
    client, _, _, _ = build()
    html = client.get("/").text
    importmap = re.search(r'"three": "\./(static/view/[^"]+)"', html).group(1)
    for path in (importmap, "static/view/view.js", "static/view/vendor/three/OrbitControls.js"):
        reply = client.get("/" + path)
        assert reply.status_code == 200 and "javascript" in reply.headers["content-type"], path
    assert "http" not in re.sub(r"<!--.*?-->", "", html).replace("http-equiv", "")  # nothing from a CDN


def test_the_vendored_three_js_is_the_release_its_readme_names() -> None:
    folder = resources.files("services.planner").joinpath("static/vendor/three")
    table = dict(re.findall(r"\| `([^`]+\.js)` \| [^|]+ \| `([0-9a-f]{64})` \|", folder.joinpath("README.md").read_text()))
    assert set(table) == {"three.module.min.js", "OrbitControls.js"}
    for name, digest in table.items():
        assert hashlib.sha256(folder.joinpath(name).read_bytes()).hexdigest() == digest, name
    assert "MIT License" in folder.joinpath("LICENSE").read_text()
