"""Tenancy and role matrices generated from the app's route table (issue 14, security).

Every route of ``create_app().routes`` (API, pages, static mounts) must be declared in :data:`ROUTES` with
what each role of its own fleet gets; path parameters are filled from :data:`PARAM_KINDS` with fleet A's
objects. A route or a path parameter missing from these tables fails :func:`test_every_route_is_declared`,
so a new endpoint cannot be forgotten.

- :func:`test_other_fleet_gets_nothing`: fleet B's tokens (every role) and B's browser sessions, on every
  route filled with A's ids, get exactly what they get for an id that was never used (same status, same body
  with the id swapped), never a 2xx; a 2xx answer (lists, counts, pages) never names one of A's objects.
- :func:`test_adding_data_to_one_fleet_changes_nothing_another_sees`: B's answers on every read route are
  byte-identical before and after A gains trips, minutes, vehicles, drivers, mappings and library entries,
  so no count or total lets B infer A's activity; A's own answers change (the check can fail).
- :func:`test_role_matrix`: each role (vehicle token, driver, viewer, manager, admin) on each route with its
  own fleet's ids gets the declared outcome.
- :func:`test_revocation_takes_effect_at_once`: a revoked token or a signed-out session is refused on the
  very next request, on the API, the stream and the pages.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import UTC, datetime

import pytest
from fastapi.routing import APIWebSocketRoute, iter_route_contexts
from sqlalchemy import select
from starlette.routing import Mount

from app.db import unit_of_work
from app.engine import car_following
from app.engine.eco_library import EcoEntry, eco_beta_for
from app.models import ColumnMapping, EcoLibraryEntry, FuelModelVersion, PemsValidation, Vehicle, VehicleDbc
from app.models import Fleet as FleetRow
from app.services import eco_library as eco_library_service
from app.services import tenancy
from tests.api.helpers import canonical_csv
from tests.api.report_helpers import M, add_trip
from tests.signin import BROWSER_ACCEPT, give_password, session_csrf, sign_in

pytestmark = pytest.mark.timeout(300)

ROLES = ("vehicle", "driver", "viewer", "manager", "admin")  # least privilege first (see the DELETE rule)
NEVER_USED = 987_654
#: Strings that name fleet A's objects (fleet, vehicles, drivers, users, files, mapping, library entry,
#: fuel model, the date of A's trips): none may appear in an answer to fleet B.
A_MARKERS = ("alpha", "2031-07-17", "0.777123")

#: Path parameter -> kind of object it names (filled with A's object of that kind), or a fixed value for
#: parameters that name no fleet object.
PARAM_KINDS: dict[str, str] = {
    "trip_id": "trip",
    "vehicle_id": "vehicle",
    "driver_id": "driver",
    "validation_id": "pems",
    "mapping_id": "mapping",
    "entry_id": "entry",
    "version_id": "fuel_model",
    "table": "=trips",
    "fmt": "=csv",
    "element_id": "=js-plotly-tester",
}


@dataclass(frozen=True)
class Spec:
    """What a route is and what each role of the route's own fleet gets (``ok`` 2xx, ``denied`` 403,
    ``hidden`` 404, ``invalid`` 422 (passed authorisation, the deliberately empty body refused), ``login``
    303 to the sign-in page, ``redirect`` another 303, ``unauth`` 401, ``conflict`` 409 (passed
    authorisation, refused by the object's state), ``skip`` not requested here)."""

    kind: str  # "api" | "page" | "public" | "static"
    roles: dict[str, str] = field(default_factory=dict)
    streaming: bool = False  # SSE or a WebSocket: refusals only here (test_live_sse.py, test_stream.py)
    tenant_scoped: bool = True  # carries an object id or lists/aggregates a fleet's data


def api(vehicle: str, driver: str, viewer: str, manager: str, admin: str, **kw) -> Spec:
    return Spec("api", dict(zip(ROLES, (vehicle, driver, viewer, manager, admin), strict=True)), **kw)


def page(vehicle: str, driver: str, viewer: str, manager: str, admin: str, **kw) -> Spec:
    return Spec("page", dict(zip(ROLES, (vehicle, driver, viewer, manager, admin), strict=True)), **kw)


OK5 = ("ok",) * 5
PUBLIC = Spec("public", tenant_scoped=False)
STATIC = Spec("static", tenant_scoped=False)

#: (method, path) -> Spec. The declared expectation the role matrix compares against.
ROUTES: dict[tuple[str, str], Spec] = {
    ("GET", "/openapi.json"): PUBLIC,
    ("GET", "/docs"): PUBLIC,
    ("GET", "/healthz"): PUBLIC,
    ("GET", "/readyz"): PUBLIC,
    ("GET", "/metrics"): PUBLIC,
    ("MOUNT", "/static/swagger-ui"): STATIC,
    ("MOUNT", "/static/ecoleaf"): STATIC,
    ("GET", "/static/plotly/plotly.min.js"): PUBLIC,
    ("GET", "/static/plotly/{element_id}.css"): PUBLIC,
    ("GET", "/"): PUBLIC,
    ("GET", "/login"): PUBLIC,
    ("POST", "/login"): PUBLIC,
    ("POST", "/logout"): PUBLIC,
    # -- API
    ("GET", "/api/v1/me"): api(*OK5),
    ("GET", "/api/v1/fleets/me"): api(*OK5),
    ("GET", "/api/v1/vehicles"): api(*OK5),
    ("GET", "/api/v1/vehicles/{vehicle_id}"): api(*OK5),
    ("GET", "/api/v1/drivers"): api(*OK5),
    ("GET", "/api/v1/drivers/{driver_id}"): api(*OK5),
    ("POST", "/api/v1/trips"): api("ok", "denied", "denied", "ok", "ok"),
    ("GET", "/api/v1/trips"): api(*OK5),
    ("GET", "/api/v1/trips/{trip_id}"): api(*OK5),
    ("GET", "/api/v1/trips/{trip_id}/minutes"): api(*OK5),
    ("DELETE", "/api/v1/trips/{trip_id}"): api("denied", "denied", "denied", "denied", "ok"),
    # the manager's request queued the trip's re-read: the admin's then finds it busy
    ("POST", "/api/v1/trips/{trip_id}/reread"): api("denied", "denied", "denied", "ok", "conflict"),
    ("POST", "/api/v1/trips/{trip_id}/pems"): api("denied", "denied", "denied", "invalid", "invalid"),
    ("GET", "/api/v1/trips/{trip_id}/pems"): api(*OK5),
    ("GET", "/api/v1/pems/{validation_id}"): api(*OK5),
    ("DELETE", "/api/v1/pems/{validation_id}"): api("denied", "denied", "denied", "denied", "ok"),
    ("GET", "/api/v1/vehicles/{vehicle_id}/pems"): api(*OK5),
    ("GET", "/api/v1/column-mappings"): api(*OK5),
    ("PUT", "/api/v1/column-mappings"): api("denied", "denied", "denied", "ok", "ok"),
    ("DELETE", "/api/v1/column-mappings/{mapping_id}"): api("denied", "denied", "denied", "ok", "ok"),
    ("GET", "/api/v1/trips/{trip_id}/summary"): api(*OK5),
    ("GET", "/api/v1/fleet/overview"): api(*OK5),
    ("GET", "/api/v1/drivers/{driver_id}/profile"): api(*OK5),
    ("GET", "/api/v1/vehicles/{vehicle_id}/quality"): api(*OK5),
    ("GET", "/api/v1/trips/{trip_id}/trajectory"): api(*(("hidden",) * 5)),  # no eco run stored for it
    ("GET", "/api/v1/fleet/worst-minutes"): api(*OK5),
    ("GET", "/api/v1/eco-library"): api(*OK5),
    ("POST", "/api/v1/eco-library/{entry_id}/retire"): api("denied", "denied", "denied", "ok", "ok"),
    ("POST", "/api/v1/eco-library/{entry_id}/restore"): api("denied", "denied", "denied", "ok", "ok"),
    ("GET", "/api/v1/exports/{table}.{fmt}"): api(*OK5),
    ("POST", "/api/v1/fuel-models"): api("denied", "denied", "denied", "invalid", "invalid"),
    ("GET", "/api/v1/fuel-models"): api("denied", "denied", "ok", "ok", "ok"),
    ("GET", "/api/v1/fuel-models/{version_id}"): api("denied", "denied", "ok", "ok", "ok"),
    ("POST", "/api/v1/fuel-models/{version_id}/activate"): api(
        "denied",
        "denied",
        "denied",
        "conflict",
        "conflict",  # a pending fit cannot be activated
    ),
    ("POST", "/api/v1/vehicles/{vehicle_id}/calibration"): api("denied", "denied", "denied", "ok", "ok"),
    ("GET", "/api/v1/vehicles/{vehicle_id}/calibrations"): api(*OK5),
    ("PUT", "/api/v1/vehicles/{vehicle_id}/dbc"): api("denied", "denied", "denied", "invalid", "invalid"),
    ("GET", "/api/v1/vehicles/{vehicle_id}/dbc"): api(*OK5),
    ("DELETE", "/api/v1/vehicles/{vehicle_id}/dbc"): api("denied", "denied", "denied", "ok", "ok"),
    ("POST", "/api/v1/vehicles/{vehicle_id}/reread"): api("denied", "denied", "denied", "ok", "ok"),
    ("POST", "/api/v1/stream"): api("ok", "denied", "denied", "denied", "denied"),  # an empty batch
    # its refusals and revocation: tests/api/test_stream.py (a vehicle's own messages only, as the POST)
    ("WEBSOCKET", "/api/v1/stream/ws"): api(*(("skip",) * 5), streaming=True),
    ("GET", "/api/v1/vehicles/{vehicle_id}/live"): api(*(("skip",) * 5), streaming=True),
    ("GET", "/api/v1/fleet/live"): api(*(("skip",) * 5), streaming=True),
    ("POST", "/api/v1/traccar"): api("invalid", "denied", "denied", "denied", "denied"),
    ("GET", "/api/v1/traccar/osmand"): api("invalid", "denied", "denied", "denied", "denied"),
    ("POST", "/api/v1/traccar/osmand"): api("invalid", "denied", "denied", "denied", "denied"),
    # -- pages (a vehicle token is no browser session: the sign-in page)
    ("GET", "/fleet"): page("login", "redirect", "ok", "ok", "ok"),  # a driver: to their own page
    ("GET", "/drivers/{driver_id}"): page("login", "ok", "ok", "ok", "ok"),
    ("GET", "/trips"): page("login", "ok", "ok", "ok", "ok"),
    ("GET", "/trips/{trip_id}"): page("login", "ok", "ok", "ok", "ok"),
    # the admin's, after the manager's queued one: the trip page saying the trip is busy
    ("POST", "/trips/{trip_id}/reread"): page("login", "denied", "denied", "redirect", "redirect"),
    ("GET", "/eco-library"): page("login", "ok", "ok", "ok", "ok"),
    ("POST", "/eco-library/{entry_id}/retire"): page("login", "denied", "denied", "redirect", "redirect"),
    ("POST", "/eco-library/{entry_id}/restore"): page("login", "denied", "denied", "redirect", "redirect"),
    ("GET", "/uploads"): page("login", "denied", "denied", "ok", "ok"),
    ("GET", "/vehicles"): page("login", "ok", "ok", "ok", "ok"),
    ("POST", "/vehicles/{vehicle_id}/reread"): page("login", "denied", "denied", "redirect", "redirect"),
    ("POST", "/vehicles/{vehicle_id}/calibration"): page("login", "denied", "denied", "redirect", "redirect"),
    ("GET", "/live/{vehicle_id}"): page("login", "ok", "ok", "ok", "ok"),
    ("GET", "/fuel-models"): page("login", "denied", "ok", "ok", "ok"),
    ("GET", "/fuel-models/{version_id}"): page("login", "denied", "ok", "ok", "ok"),
    ("POST", "/fuel-models"): page("login", "denied", "denied", "redirect", "redirect"),
    ("POST", "/fuel-models/{version_id}/activate"): page("login", "denied", "denied", "conflict", "conflict"),
    ("GET", "/pems/{validation_id}"): page("login", "denied", "ok", "ok", "ok"),
    ("GET", "/vehicles/{vehicle_id}/validation"): page("login", "denied", "ok", "ok", "ok"),
}

STATUS_OUTCOME = {401: "unauth", 403: "denied", 404: "hidden", 409: "conflict", 422: "invalid"}


def outcome(response) -> str:
    """A response in the matrix's words; a 303 is ``login`` (to the sign-in page) or ``redirect`` (a form's
    post-redirect-get, a page sending a role to its own home)."""
    status = response.status_code
    if status == 303:
        return "login" if response.headers["location"].startswith("/login") else "redirect"
    return "ok" if 200 <= status < 300 else STATUS_OUTCOME.get(status, str(status))


def route_table(app) -> list[tuple[str, str]]:
    """(method, path) of every route the app serves; a mount is ("MOUNT", path), a WebSocket ("WEBSOCKET", path)."""
    found: list[tuple[str, str]] = []
    for context in iter_route_contexts(app.routes):
        route = context.original_route
        if isinstance(route, Mount):
            found.append(("MOUNT", route.path))
            continue
        if isinstance(route, APIWebSocketRoute):
            found.append(("WEBSOCKET", context.path))
            continue
        for method in sorted((context.methods or set()) - {"HEAD"}):
            found.append((method, context.path))
    return found


PARAM = re.compile(r"{(\w+)}")


@dataclass
class Fleet:
    """One fleet's tenant (ids, tokens), its objects by kind, and its browser sessions by role."""

    tenant: object
    objects: dict[str, int]
    sessions: dict[str, tuple[str, str]] = field(default_factory=dict)  # role -> (cookie, csrf)


def fill(path: str, objects: dict[str, int], *, override: int | None = None) -> str:
    def one(match: re.Match) -> str:
        kind = PARAM_KINDS[match.group(1)]
        if kind.startswith("="):
            return kind[1:]
        return str(override if override is not None else objects[kind])

    return PARAM.sub(one, path)


_seed = [1000]


def request_kwargs(method: str, path: str, fleet: Fleet) -> dict:
    """The body a request sends: a real upload for POST /api/v1/trips (naming the fleet's driver), a real
    column mapping, and nothing elsewhere (so an authorised caller gets 422, never a side effect)."""
    if (method, path) == ("POST", "/api/v1/trips"):
        _seed[0] += 1
        return {
            "files": {"file": ("matrix.csv", canonical_csv(n=50, seed=_seed[0]))},
            "data": {"driver_id": str(fleet.objects["driver"]), "vehicle_id": str(fleet.objects["vehicle"])},
        }
    if (method, path) == ("PUT", "/api/v1/column-mappings"):
        _seed[0] += 1
        return {"json": {"source_name": f"col {_seed[0]}", "target": "speed_kmh"}}
    if method in ("POST", "PUT") and path.startswith("/api/"):
        return {"content": b"", "headers": {"Content-Type": "application/json"}}
    return {}


def call(client, method: str, path: str, spec: Spec, fleet: Fleet, role: str, url: str, *, session: bool):
    """One request as ``role`` of ``fleet``: its bearer token, or (``session``) its browser session."""
    kwargs = request_kwargs(method, path, fleet)
    headers = dict(kwargs.pop("headers", {}))
    if spec.kind == "page":
        headers["Accept"] = BROWSER_ACCEPT
    if session and role in fleet.sessions:
        cookie, csrf = fleet.sessions[role]
        headers["Cookie"] = f"ecoleaf_session={cookie}"
        headers["X-CSRF-Token"] = csrf
    else:
        headers.update(fleet.tenant.auth(role))
    return client.request(method, url, headers=headers, follow_redirects=False, **kwargs)


def _eco_entry(ratio: float) -> EcoEntry:
    beta = eco_beta_for(2.5, 2.0, k_gap_per_s2=0.08, k_speed_per_s=0.45)
    time_gap_s, standstill_gap_m = car_following.implied_equilibrium(beta)
    return EcoEntry(
        beta=tuple(beta),
        band=2,
        time_gap_s=time_gap_s,
        standstill_gap_m=standstill_gap_m,
        source="fleet",
        ratio=ratio,
        n_minutes=1,
    )


def populate(client, session_factory, tenant, *, day: datetime, ratio: float, tag: str) -> dict[str, int]:
    """A fleet's objects of every kind: an uploaded trip and a scored one (the driver's, with minutes), a
    PEMS validation, a column mapping, an eco-library entry, a fuel-model version."""
    r = client.post(
        "/api/v1/trips",
        files={"file": (f"{tag}-upload.csv", canonical_csv(seed=hash(tag) % 997))},
        data={"driver_id": str(tenant.driver_id)},
        headers=tenant.auth("vehicle"),
    )
    assert r.status_code == 202, r.text
    trip_id = add_trip(
        session_factory,
        tenant,
        vehicle_id=tenant.vehicle_id,
        driver_id=tenant.driver_id,
        started_at=day,
        minutes=[M("green", 0.31, 0.3), M("red", 0.9, 0.5, reasons=(("hard braking", 0.2),))],
    )
    with unit_of_work(session_factory) as session:
        pems = PemsValidation(
            trip_id=trip_id,
            results={"refused": "poor-match", "message": "too little in common"},
            pems_filename=f"{tag}-pems.csv",
            fuel_type="diesel",
        )
        mapping = ColumnMapping(fleet_id=tenant.fleet_id, source_name=f"{tag} speed", target="speed_kmh")
        version = FuelModelVersion(
            fleet_id=tenant.fleet_id,
            version=1,
            formula="fuel_l ~ 1",
            method=f"{tag}-method",
            params={"kind": "pending"},
        )
        dbc = VehicleDbc(
            vehicle_id=tenant.vehicle_id,
            filename=f"{tag}-radar.dbc",
            sha256="0" * 64,
            content='VERSION ""\n\nBS_:\n\nBU_: R\n\nBO_ 100 Radar: 8 R\n SG_ radar_gap : 0|16@1+ (0.01,0) [0|600] "m" R\n',
            dbc_map={},
        )
        session.add_all([pems, mapping, version, dbc])
        eco_library_service.replace_trip_candidates(
            session,
            fleet_id=tenant.fleet_id,
            vehicle_class="diesel_mpv",
            trip_id=trip_id,
            candidates=[(0, _eco_entry(ratio))],
        )
        session.flush()
        entry_id = session.scalar(select(EcoLibraryEntry.id).where(EcoLibraryEntry.source_trip_id == trip_id))
        return {
            "trip": trip_id,
            "vehicle": tenant.vehicle_id,
            "driver": tenant.driver_id,
            "pems": pems.id,
            "mapping": mapping.id,
            "entry": entry_id,
            "fuel_model": version.id,
        }


def open_sessions(client, session_factory, fleet: Fleet, slug: str) -> None:
    for role in ("driver", "viewer", "manager", "admin"):
        email = f"{role}@{slug}.test"
        give_password(session_factory, email)
        assert sign_in(client, email).status_code == 303
        cookie = client.cookies.get("ecoleaf_session")
        fleet.sessions[role] = (cookie, session_csrf(client))
        client.cookies.clear()


@pytest.fixture
def world(client, session_factory, tenant, other_tenant):
    a = Fleet(
        tenant,
        populate(
            client,
            session_factory,
            tenant,
            day=datetime(2031, 7, 17, 8, tzinfo=UTC),
            ratio=0.777123,
            tag="alpha",
        ),
    )
    b = Fleet(
        other_tenant,
        populate(
            client,
            session_factory,
            other_tenant,
            day=datetime(2026, 3, 2, 8, tzinfo=UTC),
            ratio=0.8,
            tag="beta",
        ),
    )
    open_sessions(client, session_factory, a, "alpha-fleet")
    open_sessions(client, session_factory, b, "beta-fleet")
    return a, b


def declared_routes(client) -> list[tuple[str, str, Spec]]:
    """The app's routes with their specs, DELETE last (so the objects stay for every other route)."""
    routes = [(m, p, ROUTES[(m, p)]) for m, p in route_table(client.app) if (m, p) in ROUTES]
    return sorted(routes, key=lambda r: (r[0] == "DELETE", r[1] == "/api/v1/trips/{trip_id}"))


def test_every_route_is_declared(client) -> None:
    table = route_table(client.app)
    assert len(table) > 50
    undeclared = [r for r in table if r not in ROUTES]
    assert undeclared == [], (
        f"declare these routes in ROUTES (tests/api/test_tenancy_matrix.py): {undeclared}"
    )
    stale = [r for r in ROUTES if r not in table]
    assert stale == [], f"ROUTES names routes the app no longer has: {stale}"
    unknown_params = sorted({p for _, path in table for p in PARAM.findall(path)} - PARAM_KINDS.keys())
    assert unknown_params == [], f"add these path parameters to PARAM_KINDS: {unknown_params}"
    for (method, path), spec in ROUTES.items():
        if spec.kind in ("api", "page"):
            assert set(spec.roles) == set(ROLES), (method, path)


def _leaks(text: str) -> list[str]:
    lower = text.lower()
    return [m for m in A_MARKERS if m in lower]


def test_other_fleet_gets_nothing(client, world) -> None:
    a, b = world
    checked = 0
    for method, path, spec in declared_routes(client):
        if spec.kind == "static":
            continue
        url_a = fill(path, a.objects)
        url_never = fill(path, a.objects, override=NEVER_USED)
        has_ids = url_a != url_never
        credentials = [(role, False) for role in ROLES] + [(role, True) for role in b.sessions]
        for role, via_session in credentials:
            if spec.streaming and not has_ids:
                continue  # B's own fleet stream: tests/api/test_live_sse.py
            who = f"{method} {path} as B's {role} {'session' if via_session else 'token'}"
            r = call(client, method, path, spec, b, role, url_a, session=via_session)
            assert r.status_code < 500, (who, r.status_code, r.text[:300])
            if spec.tenant_scoped:  # (a static asset may well contain the word "alpha")
                assert _leaks(r.text) == [], (who, r.status_code, r.text[:500])
            if has_ids:
                assert not 200 <= r.status_code < 300, (who, r.status_code, r.text[:300])
                never = call(client, method, path, spec, b, role, url_never, session=via_session)
                (kind,) = [PARAM_KINDS[p] for p in PARAM.findall(path) if not PARAM_KINDS[p].startswith("=")]
                swapped = never.text.replace(str(NEVER_USED), str(a.objects[kind]))
                assert (r.status_code, r.text) == (never.status_code, swapped), who
            checked += 1
    assert checked > 300


def _read_routes(client) -> list[tuple[str, str, Spec]]:
    return [
        (m, p, s)
        for m, p, s in declared_routes(client)
        if m == "GET" and s.kind in ("api", "page") and s.tenant_scoped and not s.streaming
    ]


_VOLATILE = re.compile(r'(name="csrf-token" content=")[^"]+|("(?:generated_at|now)": ")[^"]+')


def _snapshot(client, fleet: Fleet, routes, roles=ROLES) -> dict[tuple[str, str], tuple[int, str]]:
    shots = {}
    for method, path, spec in routes:
        for role in roles:
            r = call(
                client,
                method,
                path,
                spec,
                fleet,
                role,
                fill(path, fleet.objects),
                session=spec.kind == "page",
            )
            shots[(path, role)] = (r.status_code, _VOLATILE.sub(r"\1\2", r.text))
    return shots


def test_adding_data_to_one_fleet_changes_nothing_another_sees(client, session_factory, world) -> None:
    a, b = world
    routes = _read_routes(client)
    before_b, before_a = _snapshot(client, b, routes), _snapshot(client, a, routes, ("admin",))
    for k in range(2):
        r = client.post(
            "/api/v1/trips",
            files={"file": ("alpha-more.csv", canonical_csv(seed=500 + k))},
            data={"driver_id": str(a.tenant.other_driver_id), "vehicle_id": str(a.tenant.vehicle_id)},
            headers=a.tenant.auth("admin"),
        )
        assert r.status_code == 202, r.text
    add_trip(
        session_factory,
        a.tenant,
        vehicle_id=a.tenant.other_vehicle_id,
        driver_id=a.tenant.driver_id,
        started_at=datetime(2026, 3, 2, 9, tzinfo=UTC),  # B's day: a filter by date must still split fleets
        minutes=[M("red", 1.5, 0.5)] * 3,
    )
    with unit_of_work(session_factory) as session:
        fleet = session.get(FleetRow, a.tenant.fleet_id)
        tenancy.create_vehicle(session, fleet, "alpha truck", profile="diesel_mpv")
        tenancy.create_driver(session, fleet, "alpha Cem")
        session.add(ColumnMapping(fleet_id=fleet.id, source_name="alpha rpm", target="rpm"))
    after_b, after_a = _snapshot(client, b, routes), _snapshot(client, a, routes, ("admin",))
    changed_b = [key for key in before_b if before_b[key] != after_b[key]]
    assert changed_b == []
    changed_a = {path for (path, _role), shot in before_a.items() if shot != after_a[(path, _role)]}
    for path in ("/api/v1/trips", "/api/v1/fleet/overview", "/api/v1/vehicles", "/api/v1/drivers", "/trips"):
        assert path in changed_a, path  # the same requests do see A's new data: the check can fail


def test_role_matrix(client, world) -> None:
    a, _ = world
    actual: dict[tuple[str, str], dict[str, str]] = {}
    expected: dict[tuple[str, str], dict[str, str]] = {}
    for method, path, spec in declared_routes(client):
        if spec.kind not in ("api", "page"):
            continue
        got: dict[str, str] = {}
        succeeded = False
        for role in ROLES:
            want = spec.roles[role]
            if want == "skip" or (spec.streaming and want == "ok"):
                got[role] = want
                continue
            r = call(client, method, path, spec, a, role, fill(path, a.objects), session=spec.kind == "page")
            assert r.status_code < 500, (method, path, role, r.text[:300])
            result = outcome(r)
            if method == "DELETE" and succeeded and result == "hidden":
                result = "ok"  # an earlier role of this matrix deleted the object: gone, as it should be
            succeeded = succeeded or result == "ok"
            got[role] = result
        actual[(method, path)] = got
        expected[(method, path)] = dict(spec.roles)
    diff = [
        f"{m} {p}: declared {'/'.join(expected[(m, p)].values())}, got {'/'.join(got.values())}"
        for (m, p), got in actual.items()
        if got != expected[(m, p)]
    ]
    assert diff == [], "roles " + "/".join(ROLES) + ":\n" + "\n".join(diff)


def test_revocation_takes_effect_at_once(client, session_factory, world) -> None:
    a, _ = world
    vehicle_headers = a.tenant.auth("vehicle")
    assert client.get("/api/v1/me", headers=vehicle_headers).status_code == 200
    with unit_of_work(session_factory) as session:
        vehicle = session.get(Vehicle, a.tenant.vehicle_id)
        assert tenancy.revoke_tokens(session, vehicle=vehicle) == 1
    for method, url, kwargs in (
        ("GET", "/api/v1/me", {}),
        ("GET", "/api/v1/trips", {}),
        ("POST", "/api/v1/stream", {"content": b'{"feeder": "f", "session": 1}\n'}),
        ("POST", "/api/v1/trips", {"files": {"file": ("x.csv", canonical_csv(seed=77))}}),
        ("GET", f"/api/v1/traccar/osmand?token={a.tenant.tokens['vehicle']}&lat=1&lon=2", {}),
    ):
        headers = {} if "token=" in url else vehicle_headers
        r = client.request(method, url, headers=headers, **kwargs)
        assert r.status_code == 401, (method, url, r.status_code, r.text)
        assert a.tenant.tokens["vehicle"] not in r.text
    # a signed-out session: refused at once by the API and the pages
    cookie, csrf = a.sessions["manager"]
    headers = {"Cookie": f"ecoleaf_session={cookie}", "X-CSRF-Token": csrf}
    assert client.get("/api/v1/me", headers=headers).status_code == 200
    assert client.post("/logout", headers=headers, follow_redirects=False).status_code == 303
    assert client.get("/api/v1/me", headers=headers).status_code == 401
    page = client.get("/trips", headers={**headers, "Accept": BROWSER_ACCEPT}, follow_redirects=False)
    assert page.status_code == 303 and page.headers["location"].startswith("/login")
    # the other tokens of the fleet still work: revocation is per credential
    assert client.get("/api/v1/me", headers=a.tenant.auth("other_vehicle")).status_code == 200
