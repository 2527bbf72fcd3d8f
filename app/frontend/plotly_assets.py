"""plotly.js from the installed plotly package, served by ecoleaf (no CDN), under the strict CSP.

``GET /static/plotly/plotly.min.js`` is the bundle plotly ships (``plotly/package_data/plotly.min.js``, the one
plotly.py itself embeds). The Content-Security-Policy allows no inline style, and plotly.js adds two kinds of
``<style>`` element when it loads, both of which the browser would refuse (and report):

- its plot rules (modebar, hover labels, notifier) through ``Lib.addStyleRule``, unless an element with id
  ``plotly.js-style-global`` and class ``no-inline-styles`` is already on the page (plotly.js's own switch for
  strict CSP);
- the CSS of bundled libraries (maplibre), unless an element with that style's id is on the page.

So :func:`plotly_styles` reads both from the installed bundle, and each is served as a stylesheet
(``/static/plotly/<id>.css``) that the page links with that id before the script (``templates/charts.html``):
plotly.js finds them and injects nothing. Reading the bundle's text is tied to its build; when a plotly upgrade
changes it, :func:`plotly_styles` finds nothing, the page keeps working but the browser reports the refused
styles, and tests/frontend/test_plotly_assets.py fails.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import plotly
from fastapi import APIRouter
from fastapi.responses import FileResponse, Response

from app.errors import NotFound

PREFIX = "/static/plotly"
GLOBAL_STYLE_ID = "plotly.js-style-global"

#: the plot rules: ``<name>={"X .modebar": "...", ...};for(k in <name>)s=k.replace(/^,/," ,").replace(/X/g,"<X>")
#: .replace(/Y/g,"<Y>"),<lib>.addStyleRule(s,<name>[k])``
_RULES = re.compile(
    r'(\w+)=\{([^{}]*)\};for\((\w+) in \1\)(\w+)=\3\.replace\(/\^,/," ,"\)'
    r'\.replace\(/X/g,"([^"]+)"\)\.replace\(/Y/g,"([^"]+)"\)'
)
_PAIR = re.compile(r"""(?:"((?:[^"\\]|\\.)*)"|(\w+)):(?:"((?:[^"\\]|\\.)*)"|'((?:[^'\\]|\\.)*)')""")
#: a bundled library's style: ``if(!document.getElementById("<id>")){var e=document.createElement("style");
#: e.id="<id>",e.textContent='<css>'``
_INJECTED = re.compile(
    r"""if\(!document\.getElementById\("([\w-]+)"\)\)\{var (\w+)=document\.createElement\("style"\);"""
    r"""\2\.id="\1",\2\.textContent='((?:[^'\\]|\\.)*)'[,;]"""
)
_ESCAPE = re.compile(r"\\(.)", re.DOTALL)


@dataclass(frozen=True)
class PlotlyStyle:
    """A stylesheet plotly.js would inject: the id it looks for, the class that element needs, the CSS."""

    element_id: str
    css_class: str | None
    css: str

    @property
    def href(self) -> str:
        return f"{PREFIX}/{self.element_id}.css"


def bundle_path() -> Path:
    """plotly.min.js of the installed plotly package."""
    return Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"


def _unescape(text: str) -> str:
    return _ESCAPE.sub(lambda m: "\n" if m.group(1) == "n" else m.group(1), text)


def styles_of_bundle(source: str) -> tuple[PlotlyStyle, ...]:
    """The styles plotly.js's ``source`` injects when it loads (module docstring), plot rules first."""
    found = []
    rules = _RULES.search(source)
    if rules is not None:
        x_prefix, y_prefix = rules.group(5), rules.group(6)
        css = []
        for quoted, bare, double, single in _PAIR.findall(rules.group(2)):
            selector = re.sub("^,", " ,", _unescape(quoted) if quoted else bare)
            selector = selector.replace("X", x_prefix).replace("Y", y_prefix)
            css.append(f"{selector}{{{_unescape(double or single)}}}")
        found.append(PlotlyStyle(GLOBAL_STYLE_ID, "no-inline-styles", "\n".join(css) + "\n"))
    for match in _INJECTED.finditer(source):
        found.append(PlotlyStyle(match.group(1), None, _unescape(match.group(3)) + "\n"))
    return tuple(found)


@cache
def plotly_styles() -> tuple[PlotlyStyle, ...]:
    """:func:`styles_of_bundle` of the installed bundle (read once per process)."""
    return styles_of_bundle(bundle_path().read_text(encoding="utf-8"))


router = APIRouter(include_in_schema=False)

CACHE = {"Cache-Control": "public, max-age=86400"}


@router.get(PREFIX + "/plotly.min.js")
def plotly_js() -> FileResponse:
    return FileResponse(bundle_path(), media_type="text/javascript", headers=CACHE)


@router.get(PREFIX + "/{element_id}.css")
def plotly_css(element_id: str) -> Response:
    for style in plotly_styles():
        if style.element_id == element_id:
            return Response(style.css, media_type="text/css", headers=CACHE)
    raise NotFound(f"No plotly stylesheet {element_id!r}.")
