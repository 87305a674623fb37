// The mobile client: locate me (one photo) -> choose a destination (a named place or
// another photo) -> the route with swipeable photo instructions; "I am lost" relocates
// and reroutes, "Go elsewhere" picks a new destination.
//
// On a map of several floors (docs/navigation.md "Floors") each minimap shows one floor,
// with a floor switcher and "You are on floor N"; the step that changes floor is labelled
// ("⬆ Stairs", "⬇ Stairs", "Lift") and swiping past it shows the next floor; "Avoid stairs"
// asks for a step-free route. A one-floor map shows none of this.
//
// Nothing about the user is kept: the state below lives in memory for this page only
// (no cookies, no storage; requests are sent with cache: "no-store").

import { api, ApiError, type Endpoint, type FloorPlan, type Located, type Poi, type Route, type Vec3 } from "./api";
import { levelsOf, Minimap } from "./minimap";
import { contributeRequested, startContribute, wireContributeLink } from "./contribute";

const $ = <T extends HTMLElement = HTMLElement>(id: string): T => {
  const el = document.getElementById(id);
  if (!el) throw new Error(`missing #${id}`);
  return el as T;
};

type Screen = "locate" | "here" | "route";
type Purpose = "start" | "relocate" | "lost";

interface Destination {
  label: string;
  to: Endpoint;
  position: Vec3 | null;
}

const state = {
  map: "",
  plan: null as FloorPlan | null,
  pois: [] as Poi[],
  here: null as Located | null,
  dest: null as Destination | null,
  route: null as Route | null,
  step: 0,
  // After "I am lost" finds nothing, the next successful photo reroutes to the same place.
  rerouteAfterLocate: false,
  busy: false,
  // The plan's floors ([0] on a one-floor map) and the floor each minimap shows.
  levels: [0] as number[],
  view: { here: 0, route: 0 },
};

/** Several floors: the floor switcher, the floor texts and "Avoid stairs" are shown. */
const multiFloor = (): boolean => state.levels.length > 1;

let hereMap: Minimap;
let routeMap: Minimap;

// --- status line -----------------------------------------------------------------------

function setStatus(text: string | null, kind: "busy" | "error" | "info" = "info", retry?: () => void): void {
  const el = $("status");
  // While a request runs the screen below is greyed out and ignores taps.
  document.querySelector("main")?.setAttribute("aria-busy", String(kind === "busy" && text !== null));
  el.replaceChildren();
  if (text === null) {
    el.hidden = true;
    delete el.dataset.kind;
    return;
  }
  el.hidden = false;
  el.dataset.kind = kind;
  el.className = `status${kind === "error" ? " error" : ""}`;
  if (kind === "busy") {
    const sp = document.createElement("span");
    sp.className = "spinner";
    sp.setAttribute("aria-hidden", "true");
    el.append(sp);
  }
  el.append(document.createTextNode(text));
  if (retry) {
    const b = document.createElement("button");
    b.type = "button";
    b.textContent = "Try again";
    b.addEventListener("click", () => retry());
    el.append(b);
  }
}

function errorText(e: unknown): string {
  return e instanceof ApiError ? e.message : `Something went wrong: ${String(e)}`;
}

// --- screens ---------------------------------------------------------------------------

function show(screen: Screen): void {
  for (const s of ["locate", "here", "route"] as Screen[]) $(`screen-${s}`).hidden = s !== screen;
  document.body.dataset.screen = screen;
  // Move focus to the new screen's heading so screen readers and keyboards follow along.
  $(`h-${screen}`).focus({ preventScroll: true });
  window.scrollTo(0, 0);
  if (screen === "here") hereMap.draw();
  if (screen === "route") routeMap.draw();
}

function fmtM(m: number): string {
  return m < 10 ? `${m.toFixed(1)} m` : `${Math.round(m)} m`;
}

function dist2d(a: Vec3, b: Vec3): number {
  return Math.hypot(a[0] - b[0], a[2] - b[2]);
}

// --- map and places ----------------------------------------------------------------------

async function loadMap(map: string): Promise<boolean> {
  state.map = map;
  document.body.dataset.map = map;
  state.here = null; state.dest = null; state.route = null;
  setStatus("Loading the map…", "busy");
  try {
    state.pois = (await api.pois(map)).pois;
  } catch (e) {
    setStatus(errorText(e), "error", () => void loadMap(map));
    return false;
  }
  // The floor plan only draws the minimap: without it the rest still works.
  try {
    state.plan = await api.floorplan(map);
    setStatus(null);
  } catch (e) {
    state.plan = null;
    setStatus(`The minimap is not available (${errorText(e)}); positions are still shown as text.`, "info");
  }
  state.levels = levelsOf(state.plan);
  state.view = { here: state.levels[0], route: state.levels[0] };
  setupFloors();
  renderPlaces();
  show("locate");
  return true;
}

// --- floors (maps of several floors only) -------------------------------------------------

type View = "here" | "route";

/** The floor of a level-less answer (an older service, a one-floor map): the lowest. */
const levelOr0 = (v: number | undefined): number => (typeof v === "number" ? v : 0);

/** The floor a place is on: the highest floor at most 0.3 m above its height (a place is
 * given at its floor's height, which the floor as mapped may exceed by centimetres), as
 * the route service decides it; 0 without floor heights in the plan. */
function placeLevel(p: Poi): number {
  const floors = (state.plan?.properties?.levels ?? [])
    .filter((l) => typeof l.floor_y === "number")
    .sort((a, b) => (a.floor_y as number) - (b.floor_y as number));
  let level = 0;
  for (const l of floors) if ((l.floor_y as number) <= p.position[1] + 0.3) level = l.level;
  return level;
}

/** The switcher's buttons ("Floor 0", "Floor 1", ...) above both minimaps, or none. */
function setupFloors(): void {
  const multi = multiFloor();
  $("avoid-pick").hidden = !multi;
  if (!multi) ($("avoid-stairs") as HTMLInputElement).checked = false;
  for (const where of ["here", "route"] as View[]) {
    const box = $(`floors-${where}`);
    box.hidden = !multi;
    $(`floor-${where}`).hidden = !multi;
    box.replaceChildren(
      ...(multi ? state.levels : []).map((lv) => {
        const b = document.createElement("button");
        b.type = "button";
        b.className = "floor-btn";
        b.dataset.level = String(lv);
        b.textContent = `Floor ${lv}`;
        b.addEventListener("click", () => {
          state.view[where] = lv;
          if (where === "here") drawHere();
          else drawRoute();
        });
        return b;
      }),
    );
  }
}

/** The floor the user is on: where the photo was located, or the current step's floor. */
function currentLevel(where: View): number | null {
  if (where === "route") {
    const ins = state.route?.instructions[state.step];
    return ins ? levelOr0(ins.level) : null;
  }
  return state.here ? levelOr0(state.here.level) : null;
}

function renderFloors(where: View): void {
  if (!multiFloor()) return;
  const shown = state.view[where];
  const cur = currentLevel(where);
  for (const b of $(`floors-${where}`).querySelectorAll<HTMLButtonElement>("button")) {
    const lv = Number(b.dataset.level);
    b.setAttribute("aria-pressed", String(lv === shown));
    if (lv === cur) b.setAttribute("aria-current", "location");
    else b.removeAttribute("aria-current");
  }
  const el = $(`floor-${where}`);
  el.dataset.current = cur === null ? "" : String(cur);
  el.dataset.shown = String(shown);
  if (cur === null) {
    el.textContent = `Showing floor ${shown}`;
    return;
  }
  el.textContent = `You are on floor ${cur}`;
  if (cur !== shown) {
    const other = document.createElement("span");
    other.className = "showing";
    other.textContent = ` · showing floor ${shown}`;
    el.append(other);
  }
}

/** The route's path cut into its legs by floor: each point goes to the floor whose
 * instructions stand at the nearest height (path points are at their floor's height). */
function routeLegs(r: Route): { level: number; points: Vec3[] }[] {
  const heights = new Map<number, number>();
  for (const ins of r.instructions) if (!heights.has(levelOr0(ins.level))) heights.set(levelOr0(ins.level), ins.position[1]);
  const levelOf = (p: Vec3): number => {
    let best = 0, bd = Infinity;
    for (const [lv, y] of heights) if (Math.abs(p[1] - y) < bd) { bd = Math.abs(p[1] - y); best = lv; }
    return best;
  };
  const legs: { level: number; points: Vec3[] }[] = [];
  for (const p of r.path) {
    const lv = levelOf(p);
    const last = legs[legs.length - 1];
    if (last && last.level === lv) last.points.push(p);
    else legs.push({ level: lv, points: [p] });
  }
  return legs;
}

const CHANGES: Record<string, { badge: string; mark: string }> = {
  stairs_up: { badge: "⬆ Stairs", mark: "S" },
  stairs_down: { badge: "⬇ Stairs", mark: "S" },
  lift: { badge: "⇅ Lift", mark: "L" },
};

function renderPlaces(): void {
  const q = normalise(($("place-search") as HTMLInputElement).value);
  const here = state.here?.position;
  // Several floors: a place on another floor says which, after those on the user's own.
  const mine = state.here ? levelOr0(state.here.level) : null;
  const items = state.pois
    .filter((p) => normalise(p.name).includes(q) || normalise(p.id).includes(q))
    .map((p) => {
      const level = multiFloor() ? placeLevel(p) : mine;
      const same = mine === null || level === mine;
      return { p, level, d: here && same ? dist2d(here, p.position) : null, same };
    })
    .sort((a, b) => Number(b.same) - Number(a.same) || (a.d ?? 0) - (b.d ?? 0) || a.p.name.localeCompare(b.p.name));
  const ul = $("places");
  ul.replaceChildren(
    ...items.map(({ p, d, level, same }) => {
      const li = document.createElement("li");
      const b = document.createElement("button");
      b.type = "button";
      b.dataset.poi = p.id;
      const name = document.createElement("span");
      name.textContent = p.name;
      b.append(name);
      if (d !== null || !same) {
        const ds = document.createElement("span");
        ds.className = "dist";
        ds.textContent = same && d !== null ? `${fmtM(d)} away` : `on floor ${level}`;
        b.append(ds);
      }
      b.addEventListener("click", () => void goTo({ label: p.name, to: { poi: p.id }, position: p.position }));
      li.append(b);
      return li;
    }),
  );
  $("places-empty").hidden = items.length > 0;
  if (state.pois.length === 0) $("places-empty").textContent = "This map has no named places yet: use a photo of the destination.";
}

function normalise(s: string): string {
  return s.normalize("NFD").replace(/[\u0300-\u036f]/g, "").toLowerCase().trim();
}

// --- locate ----------------------------------------------------------------------------

async function locate(file: File, purpose: Purpose): Promise<void> {
  if (state.busy) return;
  state.busy = true;
  $("notfound").hidden = true;
  setStatus("Finding where this photo was taken…", "busy");
  try {
    const r = await api.localize(state.map, file, () =>
      setStatus("Still working: the server is busy. Keep this page open.", "busy"),
    );
    if (!r.found) {
      $("notfound-reason").textContent = r.reason ? `Details: ${r.reason}.` : "";
      $("notfound").hidden = false;
      $("tips-locate").hidden = true;
      $("locate-text").textContent = "Take another photo";
      setStatus(null);
      if (purpose === "lost") state.rerouteAfterLocate = true;
      show("locate");
      $("notfound").focus?.();
      return;
    }
    state.here = r;
    $("tips-locate").hidden = false;
    $("locate-text").textContent = "Locate me";
    describeHere();
    renderPlaces();
    if ((purpose === "lost" || state.rerouteAfterLocate) && state.dest) {
      state.rerouteAfterLocate = false;
      state.busy = false;
      await goTo(state.dest, "Found you again. New route: ");
      return;
    }
    setStatus(null);
    show("here");
  } catch (e) {
    setStatus(errorText(e), "error", e instanceof ApiError && e.retry ? () => void locate(file, purpose) : undefined);
  } finally {
    state.busy = false;
  }
}

function describeHere(): void {
  const h = state.here;
  if (!h) return;
  state.view.here = multiFloor() ? levelOr0(h.level) : state.levels[0];
  drawHere();
  let near = "";
  let best: { p: Poi; d: number } | null = null;
  for (const p of state.pois) {
    const d = dist2d(h.position, p.position);
    if (!best || d < best.d) best = { p, d };
  }
  if (best) near = `You are about ${fmtM(best.d)} from ${best.p.name}. `;
  $("where").textContent =
    `${near}The blue dot is you and the arrow points the way you face; purple dots are the named places ` +
    `(x ${h.position[0].toFixed(1)} m, z ${h.position[2].toFixed(1)} m, heading ${Math.round(h.heading_deg)}°).`;
}

function drawHere(): void {
  const h = state.here;
  if (!h) return;
  if (!multiFloor()) {
    hereMap.set({ plan: state.plan, me: h, pois: state.pois });
    return;
  }
  const lv = state.view.here;
  const pois = state.pois.filter((p) => placeLevel(p) === lv);
  hereMap.set({ plan: state.plan, level: lv, me: levelOr0(h.level) === lv ? h : null, pois });
  renderFloors("here");
}

// --- destination by photo ----------------------------------------------------------------

async function destinationFromPhoto(file: File): Promise<void> {
  if (state.busy) return;
  state.busy = true;
  setStatus("Finding the place in your photo…", "busy");
  try {
    const r = await api.localize(state.map, file, () =>
      setStatus("Still working: the server is busy. Keep this page open.", "busy"),
    );
    state.busy = false;
    if (!r.found) {
      setStatus(
        "We could not find the place in that photo. Choose a photo of textured areas " +
          "(shelves, posters, doors), not of a single chair or moved furniture, taken with a steady hand.",
        "error",
      );
      return;
    }
    await goTo({ label: "the place in your photo", to: { position: r.position }, position: r.position });
  } catch (e) {
    setStatus(errorText(e), "error", e instanceof ApiError && e.retry ? () => void destinationFromPhoto(file) : undefined);
  } finally {
    state.busy = false;
  }
}

// --- route -----------------------------------------------------------------------------

async function goTo(dest: Destination, prefix = ""): Promise<void> {
  const here = state.here;
  if (!here || state.busy) return;
  state.busy = true;
  state.dest = dest;
  setStatus(`Planning the route to ${dest.label}…`, "busy");
  try {
    const avoid = multiFloor() && ($("avoid-stairs") as HTMLInputElement).checked ? ["stairs"] : [];
    const r = await api.route(state.map, { position: here.position }, dest.to, here.heading_deg, avoid);
    state.route = r;
    const note = $("avoid-note");
    note.hidden = !avoid.length;
    note.textContent = r.avoid_failed
      ? `No step-free route: ${r.reason ?? "no route avoids the stairs"}. This route takes the stairs.`
      : "Step-free route: no stairs.";
    note.dataset.failed = String(!!r.avoid_failed);
    $("dest-name").textContent = dest.label;
    // Where this route starts and ends, for anyone checking the page (and the tests).
    $("screen-route").dataset.from = r.path[0]?.join(",") ?? "";
    $("screen-route").dataset.to = r.path[r.path.length - 1]?.join(",") ?? "";
    renderSteps(r);
    setStatus(prefix ? `${prefix}${fmtM(r.length_m)}.` : null, "info");
    show("route");
    goStep(0);
  } catch (e) {
    let msg = errorText(e);
    if (e instanceof ApiError && e.status === 400) {
      msg += " Take a photo from another spot with “Locate me again”, or choose another place.";
    }
    setStatus(msg, "error", e instanceof ApiError && e.retry ? () => void goTo(dest, prefix) : undefined);
    if (document.body.dataset.screen !== "here") show("here");
  } finally {
    state.busy = false;
  }
}

const ICONS: Record<string, string> = {
  start: "↑", straight: "↑", left: "←", right: "→", slight_left: "↖", slight_right: "↗", around: "↩", arrive: "◉",
  stairs_up: "⬆", stairs_down: "⬇", lift: "⇅",
};

function renderSteps(r: Route): void {
  const n = r.instructions.length;
  $("steps").replaceChildren(
    ...r.instructions.map((ins, i) => {
      const li = document.createElement("li");
      li.className = "step";
      li.dataset.index = String(i);
      li.dataset.action = ins.action;
      li.setAttribute("role", "group");
      li.setAttribute("aria-roledescription", "slide");
      li.setAttribute("aria-label", `Step ${i + 1} of ${n}`);
      const card = document.createElement("div");
      card.className = "card";
      const photo = document.createElement("div");
      photo.className = "photo";
      photo.textContent = ins.image_url ? "Loading the photo…" : "No photo for this step";
      const text = document.createElement("p");
      text.className = "text";
      const icon = document.createElement("span");
      icon.className = "icon";
      icon.setAttribute("aria-hidden", "true");
      icon.textContent = ICONS[ins.action] ?? "•";
      text.append(icon, document.createTextNode(ins.text));
      const meta = document.createElement("p");
      meta.className = "meta";
      meta.textContent = `Step ${i + 1} of ${n}` + (multiFloor() ? ` · Floor ${levelOr0(ins.level)}` : "") +
        (ins.action === "arrive" ? "" : ` · ${fmtM(remainingFrom(r, i))} to go from here`);
      card.append(photo);
      const change = CHANGES[ins.action];
      if (change) {
        // The change of floor, unmissable: what to take and to which floor.
        const badge = document.createElement("p");
        badge.className = "change";
        badge.dataset.change = ins.action;
        const next = r.instructions[i + 1];
        badge.textContent = change.badge + (next ? ` · to floor ${levelOr0(next.level)}` : "");
        card.append(badge);
      }
      card.append(text, meta);
      li.append(card);
      return li;
    }),
  );
}

function remainingFrom(r: Route, i: number): number {
  return r.instructions.slice(i).reduce((s, ins) => s + ins.distance_m, 0);
}

/** The photo of a step, fetched only when the step is shown or next (as the study's client). */
function ensurePhoto(i: number): void {
  const r = state.route;
  const li = $("steps").children[i] as HTMLElement | undefined;
  if (!r || !li || i >= r.instructions.length) return;
  const ins = r.instructions[i];
  const holder = li.querySelector<HTMLElement>(".photo");
  if (!ins.image_url || !holder || holder.querySelector("img")) return;
  const img = document.createElement("img");
  img.alt = `Photo of step ${i + 1}: ${ins.text} The path is drawn on it.`;
  img.decoding = "async";
  img.addEventListener("load", () => {
    holder.dataset.loaded = "1";
    holder.firstChild?.nodeType === Node.TEXT_NODE && holder.firstChild.remove();
  });
  img.addEventListener("error", () => {
    img.remove();
    holder.dataset.loaded = "error";
    holder.textContent = "The photo could not be loaded (routes are kept for a while only).";
  });
  img.src = ins.image_url;
  holder.append(img);
}

function goStep(i: number): void {
  const r = state.route;
  if (!r) return;
  const n = r.instructions.length;
  state.step = Math.max(0, Math.min(n - 1, i));
  const track = $("steps");
  track.style.transform = `translateX(${-100 * state.step}%)`;
  [...track.children].forEach((li, j) => {
    const cur = j === state.step;
    li.setAttribute("aria-hidden", String(!cur));
    (li as HTMLElement).inert = !cur;
  });
  track.dataset.current = String(state.step);
  ensurePhoto(state.step);
  ensurePhoto(state.step + 1);
  const ins = r.instructions[state.step];
  $("step-of").textContent = `Step ${state.step + 1} of ${n}`;
  ($("prev") as HTMLButtonElement).disabled = state.step === 0;
  ($("next") as HTMLButtonElement).disabled = state.step === n - 1;
  const left = remainingFrom(r, state.step);
  $("remaining").textContent = ins.action === "arrive" ? "You have arrived." : `${fmtM(left)} to go`;
  $("remaining").dataset.remaining = left.toFixed(2);
  // The floor of this step is shown: swiping past the stairs shows the floor they lead to.
  state.view.route = levelOr0(ins.level);
  drawRoute();
}

function drawRoute(): void {
  const r = state.route;
  if (!r) return;
  const ins = r.instructions[state.step];
  if (!multiFloor()) {
    routeMap.set({
      plan: state.plan,
      me: state.step === 0 && state.here ? state.here : null,
      path: r.path,
      step: ins.position,
      goal: r.path[r.path.length - 1] ?? null,
    });
    return;
  }
  const lv = state.view.route;
  const on = (i: number) => levelOr0(r.instructions[i]?.level) === lv;
  const marks: { position: Vec3; label: string }[] = [];
  r.instructions.forEach((it, i) => {
    const change = CHANGES[it.action];
    if (change && on(i)) marks.push({ position: it.position, label: change.mark });
    const before = CHANGES[r.instructions[i - 1]?.action ?? ""];
    if (before && on(i)) marks.push({ position: it.position, label: before.mark }); // off the stairs
  });
  const last = r.instructions.length - 1;
  routeMap.set({
    plan: state.plan,
    level: lv,
    me: state.step === 0 && state.here && on(0) ? state.here : null,
    path: null,
    legs: routeLegs(r).filter((l) => l.level === lv).map((l) => l.points),
    frame: r.path,
    step: on(state.step) ? ins.position : null,
    goal: on(last) ? r.path[r.path.length - 1] ?? null : null,
    marks,
  });
  renderFloors("route");
}

function setupCarousel(): void {
  const car = $("carousel");
  const track = $("steps");
  let x0: number | null = null;
  let id = -1;
  car.addEventListener("pointerdown", (e) => {
    x0 = e.clientX; id = e.pointerId;
    track.style.transition = "none";
  });
  car.addEventListener("pointermove", (e) => {
    if (x0 === null || e.pointerId !== id) return;
    const dx = e.clientX - x0;
    track.style.transform = `translateX(calc(${-100 * state.step}% + ${dx}px))`;
  });
  const end = (e: PointerEvent) => {
    if (x0 === null || e.pointerId !== id) return;
    const dx = e.clientX - x0;
    x0 = null;
    track.style.transition = "";
    // A third of a slide or a flick of 40 px turns the page; less springs back.
    const w = car.clientWidth || 1;
    if (dx < -Math.min(40, w / 3)) goStep(state.step + 1);
    else if (dx > Math.min(40, w / 3)) goStep(state.step - 1);
    else goStep(state.step);
  };
  car.addEventListener("pointerup", end);
  car.addEventListener("pointercancel", end);
  car.addEventListener("keydown", (e) => {
    const n = state.route?.instructions.length ?? 0;
    const to = { ArrowRight: state.step + 1, ArrowLeft: state.step - 1, Home: 0, End: n - 1 }[e.key];
    if (to === undefined) return;
    e.preventDefault();
    goStep(to);
  });
  $("prev").addEventListener("click", () => goStep(state.step - 1));
  $("next").addEventListener("click", () => goStep(state.step + 1));
}

// --- wiring ----------------------------------------------------------------------------

function onPhoto(id: string, handler: (f: File) => void): void {
  const input = $(id) as HTMLInputElement;
  input.addEventListener("change", () => {
    const f = input.files?.[0];
    // Cleared so that choosing the same photo again still fires "change".
    input.value = "";
    if (f) handler(f);
  });
}

async function start(): Promise<void> {
  if (contributeRequested()) return startContribute(); // photographing for the map: contribute.ts
  wireContributeLink();
  hereMap = new Minimap($("minimap-here") as HTMLCanvasElement);
  routeMap = new Minimap($("minimap-route") as HTMLCanvasElement);
  setupCarousel();
  onPhoto("photo", (f) => void locate(f, "start"));
  onPhoto("relocate-photo", (f) => void locate(f, "relocate"));
  onPhoto("lost-photo", (f) => void locate(f, "lost"));
  onPhoto("dest-photo", (f) => void destinationFromPhoto(f));
  $("place-search").addEventListener("input", renderPlaces);
  $("elsewhere").addEventListener("click", () => {
    setStatus(null);
    ($("place-search") as HTMLInputElement).value = "";
    renderPlaces();
    describeHere();
    show("here");
  });
  const mapSel = $("map") as HTMLSelectElement;
  mapSel.addEventListener("change", () => void loadMap(mapSel.value));

  if ("serviceWorker" in navigator && window.isSecureContext) {
    navigator.serviceWorker.register("sw.js", { scope: "./" }).catch(() => {
      /* installability only: the page works without it */
    });
  }

  const want = new URLSearchParams(location.search).get("map");
  let maps: string[];
  setStatus("Loading…", "busy");
  try {
    maps = (await api.maps()).maps;
  } catch (e) {
    setStatus(errorText(e), "error", () => void start());
    return;
  }
  if (maps.length === 0) {
    setStatus("No map is published yet. Ask the building's operator for a link.", "error");
    return;
  }
  if (want !== null && !maps.includes(want)) {
    // Offer the maps there are rather than a dead end; nothing can be located meanwhile.
    const pick = new Option("Building…", "", true, true);
    pick.disabled = true;
    mapSel.replaceChildren(pick, ...maps.map((m) => new Option(m, m)));
    $("map-pick").hidden = false;
    setStatus(`There is no map “${want}” here. Check the link you were given, or choose a building at the top right.`, "error");
    return;
  }
  const map = want ?? maps[0];
  mapSel.replaceChildren(...maps.map((m) => new Option(m, m, m === map, m === map)));
  $("map-pick").hidden = maps.length < 2;
  if (!(await loadMap(map))) return;
  const from = startFromLink();
  if (from) {
    state.here = from;
    describeHere();
    renderPlaces();
    show("here");
  }
}

/** A test and kiosk hook: `?from=x,y,z` (a position in the map's frame, as /localize
 * answers it; optional `&heading=deg`, default 0, and `&level=k`, the floor, default 0)
 * stands in for a located photo, so that the page opens on "You are here" there. Without
 * it the page starts at "Locate me" as before. */
function startFromLink(): Located | null {
  const q = new URLSearchParams(location.search);
  const xyz = (q.get("from") ?? "").split(",").map(Number);
  if (xyz.length !== 3 || !xyz.every(Number.isFinite)) return null;
  const heading = Number(q.get("heading") ?? 0);
  const level = Number(q.get("level") ?? 0);
  return {
    found: true, position: xyz as Vec3, heading_deg: Number.isFinite(heading) ? heading : 0,
    inliers: 0, map_version: "", elapsed_ms: 0, level: Number.isInteger(level) ? level : 0,
  };
}

if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", () => void start());
else void start();
