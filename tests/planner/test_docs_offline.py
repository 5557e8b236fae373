"""/docs and /redoc work offline (issue 18, item 6): every script, style and icon they load is a
local URL of the planner's own app, and each answers 200."""

from __future__ import annotations

import re

import pytest

from tests.planner.test_app import build


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_the_api_docs_load_their_assets_from_the_app(page):
    client, _, _, _ = build()
    r = client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    urls = [a or b for a, b in re.findall(r"""(?:src|href|spec-url)\s*=\s*["']([^"']+)["']|url:\s*["']([^"']+)["']""",
                                          r.text)]
    assert urls and not [u for u in urls if not u.startswith("/")], urls  # nothing from another host
    assert "http://" not in r.text and "https://" not in r.text
    assets = [u for u in urls if u.startswith("/static/docs/")]
    assert len(assets) >= 2, urls  # the script and the style (or icon)
    for url in urls:
        got = client.get(url)
        assert got.status_code == 200 and got.content, url
    if page == "/docs":
        assert any(u.endswith("swagger-ui-bundle.js") for u in urls) and any(u.endswith("swagger-ui.css") for u in urls)
        js = client.get("/static/docs/swagger-ui-bundle.js")
        assert "javascript" in js.headers["content-type"] and len(js.content) > 500_000
    else:
        assert any(u.endswith("redoc.standalone.js") for u in urls)
        assert "fonts.googleapis" not in r.text


def test_the_openapi_document_the_docs_read_is_served():
    client, _, _, _ = build()
    assert client.get("/openapi.json").json()["info"]["title"] == "ParticleFormer planner"
