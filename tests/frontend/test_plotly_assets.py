"""plotly.js is served from the installed plotly package, with the stylesheets it would otherwise inject (the
CSP allows no inline style): every ``<style>`` the bundle can create is found, so none is created."""

from __future__ import annotations

import re
from pathlib import Path

import plotly

from app.frontend.plotly_assets import GLOBAL_STYLE_ID, bundle_path, plotly_styles, styles_of_bundle


def test_the_bundle_is_the_installed_plotly_packages():
    path = bundle_path()
    assert path.is_file() and path.stat().st_size > 1_000_000
    assert path.parent.parent == Path(plotly.__file__).resolve().parent  # plotly/package_data/plotly.min.js
    assert re.search(r"plotly\.js v\d+\.\d+\.\d+", path.read_text(encoding="utf-8")[:300])


def test_every_style_element_the_bundle_makes_is_served():
    source = bundle_path().read_text(encoding="utf-8")
    styles = plotly_styles()
    created = len(re.findall(r'createElement\("style"\)', source))
    assert len(styles) == created  # plotly's addStyleRule and each bundled library's own
    rules = styles[0]
    assert rules.element_id == GLOBAL_STYLE_ID and rules.css_class == "no-inline-styles"
    assert rules.css.count("{") > 40
    assert ".js-plotly-plot .plotly .modebar{" in rules.css and ".plotly-notifier{" in rules.css
    for style in styles[1:]:
        assert f'getElementById("{style.element_id}")' in source and style.css_class is None
        assert style.href == f"/static/plotly/{style.element_id}.css"


def test_a_bundle_of_another_build_yields_nothing_rather_than_garbage():
    assert styles_of_bundle("var x = 1;") == ()


def test_the_assets_are_served(client):
    js = client.get("/static/plotly/plotly.min.js")
    assert js.status_code == 200 and js.headers["content-type"].startswith("text/javascript")
    assert len(js.content) == bundle_path().stat().st_size
    for style in plotly_styles():
        css = client.get(style.href)
        assert css.status_code == 200 and css.headers["content-type"].startswith("text/css")
        assert css.text == style.css
    assert client.get("/static/plotly/nothing.css").status_code == 404
