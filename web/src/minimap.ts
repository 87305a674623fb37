// The minimap: the map's floor plan seen from above (x right, z down the page, as the
// dashboard and the server's minimap draw it), with the user, the route and the step shown.
// On a map of several floors it draws one floor (`level`): that floor's features and the
// parts of the route on it, in a frame that stays put when the floor changes.

import type { Feature, FloorPlan, Vec3 } from "./api";

type Ring = [number, number][];
type Poly = Ring[]; // outer ring, then holes

export interface MinimapState {
  plan: FloorPlan | null;
  me?: { position: Vec3; heading_deg: number } | null;
  path?: Vec3[] | null;
  goal?: Vec3 | null;
  step?: Vec3 | null;
  pois?: { name: string; position: Vec3 }[];
  /** The floor shown: only its features are drawn (absent: all, as on a one-floor map). */
  level?: number | null;
  /** Pieces of the route drawn besides `path` (a route's legs on the floor shown). */
  legs?: Vec3[][];
  /** Points that only widen the view (the whole route, so that the frame keeps still). */
  frame?: Vec3[];
  /** Where the route changes floor: a purple square with the connector's initial. */
  marks?: { position: Vec3; label: string }[];
}

/** The floor of a feature: `properties.level`, 0 when a plan predates floors. */
export function featureLevel(f: Feature): number {
  const v = f.properties.level;
  return typeof v === "number" && Number.isFinite(v) ? v : 0;
}

/** The floors a plan has, lowest first ([0] for a one-floor plan, or an empty one). */
export function levelsOf(plan: FloorPlan | null): number[] {
  const s = new Set<number>((plan?.features ?? []).map(featureLevel));
  return s.size ? [...s].sort((a, b) => a - b) : [0];
}

function polygons(plan: FloorPlan, kind: string, level: number | null = null): Poly[] {
  const out: Poly[] = [];
  for (const f of plan.features) {
    if (f.properties.kind !== kind) continue;
    if (level !== null && featureLevel(f) !== level) continue;
    if (f.geometry.type === "Polygon") out.push(f.geometry.coordinates as Poly);
    else if (f.geometry.type === "MultiPolygon") out.push(...(f.geometry.coordinates as Poly[]));
  }
  // An empty geometry (a room seen everywhere has an empty "unknown") has no rings.
  return out.filter((poly) => poly.length > 0 && poly[0].length > 0);
}

// Never seen by a camera (not walkable): grey-blue with darker diagonals, unlike the
// free floor (off-white), obstacles (brown) and outside (light grey).
const UNKNOWN_FILL = "#b4c0d2";
const UNKNOWN_HATCH = "#6f7f9b";

/** 8 CSS px tiles of diagonals over UNKNOWN_FILL, drawn at the device's resolution (a
 * tile scaled up by the pattern would blur), repeated as a canvas pattern. */
export function unknownPattern(g: CanvasRenderingContext2D, dpr: number): CanvasPattern | string {
  const n = Math.max(1, Math.round(8 * dpr));
  const t = document.createElement("canvas");
  t.width = t.height = n;
  const h = t.getContext("2d");
  if (!h) return UNKNOWN_FILL;
  h.scale(n / 8, n / 8);
  h.fillStyle = UNKNOWN_FILL;
  h.fillRect(0, 0, 8, 8);
  h.strokeStyle = UNKNOWN_HATCH; h.lineWidth = 1.5;
  h.beginPath();
  h.moveTo(0, 8); h.lineTo(8, 0);
  h.moveTo(-2, 2); h.lineTo(2, -2);
  h.moveTo(6, 10); h.lineTo(10, 6);
  h.stroke();
  const pat = g.createPattern(t, "repeat");
  if (!pat) return UNKNOWN_FILL;
  pat.setTransform(new DOMMatrix([8 / n, 0, 0, 8 / n, 0, 0])); // one tile pixel per device pixel
  return pat;
}

export class Minimap {
  private state: MinimapState = { plan: null };

  constructor(private readonly canvas: HTMLCanvasElement) {
    // Redraw at the new width when the phone turns or the page reflows.
    new ResizeObserver(() => this.draw()).observe(canvas);
  }

  set(state: MinimapState): void {
    this.state = state;
    this.draw();
  }

  draw(): void {
    const c = this.canvas;
    const cssW = c.clientWidth;
    if (cssW === 0) return; // hidden: drawn when shown
    const { plan } = this.state;
    const level = this.state.level ?? null;
    const pts: [number, number][] = [];
    if (plan) {
      // Every floor's outline sets the view, so that switching floors does not move it.
      for (const kind of ["boundary", "walkable", "unknown"]) for (const poly of polygons(plan, kind)) pts.push(...poly[0]);
    }
    const extra = [this.state.me?.position, ...(this.state.path ?? []), ...(this.state.legs ?? []).flat(),
      ...(this.state.frame ?? []), this.state.goal].filter(Boolean) as Vec3[];
    for (const p of extra) pts.push([p[0], p[2]]);
    if (pts.length === 0) {
      c.height = 0;
      c.removeAttribute("data-drawn");
      return;
    }
    let [xmin, zmin, xmax, zmax] = [Infinity, Infinity, -Infinity, -Infinity];
    for (const [x, z] of pts) {
      xmin = Math.min(xmin, x); xmax = Math.max(xmax, x);
      zmin = Math.min(zmin, z); zmax = Math.max(zmax, z);
    }
    const pad = 0.4;
    xmin -= pad; zmin -= pad; xmax += pad; zmax += pad;
    const scale = cssW / Math.max(xmax - xmin, 1e-6);
    // Tall rooms would push the instructions off a phone screen: cap the height.
    const cssH = Math.min(Math.round((zmax - zmin) * scale), Math.round(window.innerHeight * 0.45));
    const s = Math.min(scale, cssH / Math.max(zmax - zmin, 1e-6));
    const ox = (cssW - (xmax - xmin) * s) / 2, oz = (cssH - (zmax - zmin) * s) / 2;
    // A plan with a never-seen area gets a key strip under it (with the 1 m bar), so that
    // neither covers part of the room.
    const unknown = plan ? polygons(plan, "unknown", level) : [];
    const keyH = unknown.length ? 26 : 0;
    const dpr = window.devicePixelRatio || 1;
    c.width = Math.round(cssW * dpr);
    c.height = Math.round((cssH + keyH) * dpr);
    c.style.height = `${cssH + keyH}px`;
    const g = c.getContext("2d");
    if (!g) return;
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    const X = (x: number) => ox + (x - xmin) * s;
    const Z = (z: number) => oz + (z - zmin) * s;

    g.fillStyle = "#d9dde3";
    g.fillRect(0, 0, cssW, cssH);
    const fillPolys = (polys: Poly[], fill: string | CanvasPattern, stroke?: string, width = 1) => {
      for (const poly of polys) {
        g.beginPath();
        for (const ring of poly) {
          ring.forEach(([x, z], i) => (i === 0 ? g.moveTo(X(x), Z(z)) : g.lineTo(X(x), Z(z))));
          g.closePath();
        }
        g.fillStyle = fill;
        g.fill("evenodd");
        if (stroke) { g.strokeStyle = stroke; g.lineWidth = width; g.stroke(); }
      }
    };
    if (plan) {
      const walk = polygons(plan, "walkable", level);
      const boundary = polygons(plan, "boundary", level);
      fillPolys(boundary, "#8a837b");
      fillPolys(walk.length ? walk : boundary, "#fbfaf6");
      // Before the obstacles: what was seen stays on top of what was not.
      fillPolys(unknown, unknownPattern(g, dpr), "#56647d", 1);
      fillPolys(polygons(plan, "obstacle", level), "#8a837b");
      for (const poly of boundary) {
        g.beginPath();
        poly[0].forEach(([x, z], i) => (i === 0 ? g.moveTo(X(x), Z(z)) : g.lineTo(X(x), Z(z))));
        g.closePath();
        g.strokeStyle = "#2b2b2b"; g.lineWidth = 2; g.stroke();
      }
    }
    for (const p of this.state.pois ?? []) {
      g.fillStyle = "#5b2a86";
      g.beginPath(); g.arc(X(p.position[0]), Z(p.position[2]), 3.5, 0, 2 * Math.PI); g.fill();
    }
    const path = this.state.path;
    const lines = [path, ...(this.state.legs ?? [])].filter((l): l is Vec3[] => !!l && l.length >= 2);
    for (const line of lines) {
      g.lineJoin = "round"; g.lineCap = "round";
      g.strokeStyle = "#ffffff"; g.lineWidth = 8;
      g.beginPath(); line.forEach((p, i) => (i === 0 ? g.moveTo(X(p[0]), Z(p[2])) : g.lineTo(X(p[0]), Z(p[2])))); g.stroke();
      g.strokeStyle = "#0b4f9c"; g.lineWidth = 4.5; g.stroke();
    }
    for (const m of this.state.marks ?? []) {
      // Where to change floor (as the server's minimap marks it): a purple square, its initial.
      const mx = X(m.position[0]), mz = Z(m.position[2]);
      g.fillStyle = "#5b2a86"; g.strokeStyle = "#fff"; g.lineWidth = 2;
      g.fillRect(mx - 9, mz - 9, 18, 18); g.strokeRect(mx - 9, mz - 9, 18, 18);
      g.fillStyle = "#fff"; g.font = "bold 12px system-ui, sans-serif";
      g.textAlign = "center"; g.textBaseline = "middle";
      g.fillText(m.label, mx, mz + 0.5);
      g.textAlign = "start"; g.textBaseline = "alphabetic";
    }
    const goal = this.state.goal ?? (path && path.length ? path[path.length - 1] : null);
    if (goal) {
      const gx = X(goal[0]), gz = Z(goal[2]);
      g.fillStyle = "#c62828"; g.strokeStyle = "#fff"; g.lineWidth = 2;
      g.beginPath(); g.moveTo(gx, gz); g.arc(gx, gz - 14, 7, Math.PI * 0.8, Math.PI * 0.2); g.closePath(); g.fill(); g.stroke();
      g.fillStyle = "#fff"; g.beginPath(); g.arc(gx, gz - 14, 2.5, 0, 2 * Math.PI); g.fill();
    }
    const step = this.state.step;
    if (step) {
      g.strokeStyle = "#e65100"; g.lineWidth = 3.5;
      g.beginPath(); g.arc(X(step[0]), Z(step[2]), 11, 0, 2 * Math.PI); g.stroke();
    }
    const me = this.state.me;
    if (me) {
      const mx = X(me.position[0]), mz = Z(me.position[2]);
      // Heading per DESIGN.md: atan2(dz, dx) on the floor; z grows down the page, as here.
      const h = (me.heading_deg * Math.PI) / 180;
      g.fillStyle = "rgba(11, 79, 156, 0.25)";
      g.beginPath(); g.moveTo(mx, mz); g.arc(mx, mz, 34, h - 0.5, h + 0.5); g.closePath(); g.fill();
      g.fillStyle = "#0b4f9c"; g.strokeStyle = "#fff"; g.lineWidth = 3;
      g.beginPath(); g.arc(mx, mz, 8, 0, 2 * Math.PI); g.fill(); g.stroke();
      g.fillStyle = "#0b4f9c";
      g.beginPath();
      g.moveTo(mx + Math.cos(h) * 20, mz + Math.sin(h) * 20);
      g.lineTo(mx + Math.cos(h + 2.6) * 9, mz + Math.sin(h + 2.6) * 9);
      g.lineTo(mx + Math.cos(h - 2.6) * 9, mz + Math.sin(h - 2.6) * 9);
      g.closePath(); g.fill();
    }
    // A one-metre bar, so distances on the picture can be judged.
    g.font = "12px system-ui, sans-serif";
    if (!keyH) {
      g.fillStyle = "rgba(255, 255, 255, 0.85)";
      g.fillRect(4, 4, s + 40, 20);
      g.strokeStyle = "#1b1f24"; g.lineWidth = 3;
      g.beginPath(); g.moveTo(10, 14); g.lineTo(10 + s, 14); g.stroke();
      g.fillStyle = "#1b1f24"; g.fillText("1 m", 14 + s, 18);
    } else {
      // The key: the 1 m bar, then what the hatching means (the one kind nobody would guess).
      const y = cssH + keyH / 2;
      g.fillStyle = "#ffffff";
      g.fillRect(0, cssH, cssW, keyH);
      g.strokeStyle = "#b8bec7"; g.lineWidth = 1;
      g.beginPath(); g.moveTo(0, cssH + 0.5); g.lineTo(cssW, cssH + 0.5); g.stroke();
      g.strokeStyle = "#1b1f24"; g.lineWidth = 3;
      g.beginPath(); g.moveTo(10, y); g.lineTo(10 + s, y); g.stroke();
      g.fillStyle = "#1b1f24"; g.fillText("1 m", 14 + s, y + 4);
      const kx = 14 + s + g.measureText("1 m").width + 18;
      g.fillStyle = unknownPattern(g, dpr);
      g.fillRect(kx, y - 6, 12, 12);
      g.strokeStyle = "#56647d"; g.lineWidth = 1; g.strokeRect(kx + 0.5, y - 5.5, 11, 11);
      g.fillStyle = "#1b1f24"; g.fillText("unknown (never seen)", kx + 17, y + 4);
    }
    // Where plan coordinates land (CSS px = ox + (x - xmin) * s): for tests and tooling.
    c.dataset.view = [ox, oz, s, xmin, zmin].map((v) => v.toFixed(4)).join(",");
    c.dataset.drawn = [me ? "me" : "", path || lines.length ? "path" : "", plan ? "plan" : "",
      unknown.length ? "unknown" : ""].filter(Boolean).join(" ");
    // The floor drawn, on a map of several floors only.
    if (level === null) c.removeAttribute("data-level");
    else c.dataset.level = String(level);
  }
}
