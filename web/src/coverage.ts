// The feedback's picture: the map from above (x right, z down the page, as the minimap),
// its floor plan, how many directions photos look in near each spot of the floor (the
// coverage grid), every camera with its view direction (the contributor's own in blue),
// and numbered markers where to photograph next.

import { unknownPattern } from "./minimap";

type Ring = [number, number][];
type Poly = Ring[];

export interface Camera {
  name: string;
  x: number;
  z: number;
  heading_deg: number;
  mine: boolean;
}

export interface Marker {
  kind: "few_views" | "not_joined";
  marker: number;
  x?: number;
  z?: number;
}

export interface Coverage {
  cell_m: number;
  origin: [number, number];
  values: number[][]; // rows along z, columns along x; share of 8 directions, -1 off the floor
  extent: [number, number, number, number];
  cameras: Camera[];
  floorplan: { boundary: Poly[]; walkable: Poly[]; obstacle: Poly[]; unknown: Poly[] };
  map_version: string;
}

// Three classes a legend can name: none, a few directions, many.
export const CELL_COLOURS = { none: "rgba(214, 64, 36, 0.55)", few: "rgba(240, 160, 20, 0.5)", many: "rgba(36, 150, 80, 0.42)" };

export function drawCoverage(c: HTMLCanvasElement, cov: Coverage, markers: Marker[]): void {
  const cssW = c.clientWidth;
  if (cssW === 0) return;
  const [x0, z0, x1, z1] = cov.extent;
  const pad = 0.3;
  const xmin = x0 - pad, zmin = z0 - pad, w = x1 - x0 + 2 * pad, d = z1 - z0 + 2 * pad;
  let s = cssW / Math.max(w, 1e-6);
  const cssH = Math.min(Math.round(d * s), Math.round(window.innerHeight * 0.6));
  s = Math.min(s, cssH / Math.max(d, 1e-6));
  const ox = (cssW - w * s) / 2, oz = (cssH - d * s) / 2;
  const dpr = window.devicePixelRatio || 1;
  c.width = Math.round(cssW * dpr);
  c.height = Math.round(cssH * dpr);
  c.style.height = `${cssH}px`;
  const g = c.getContext("2d");
  if (!g) return;
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  const X = (x: number) => ox + (x - xmin) * s;
  const Z = (z: number) => oz + (z - zmin) * s;

  g.fillStyle = "#d9dde3";
  g.fillRect(0, 0, cssW, cssH);
  const fill = (polys: Poly[], style: string | CanvasPattern) => {
    for (const poly of polys) {
      g.beginPath();
      for (const ring of poly) {
        ring.forEach(([x, z], i) => (i === 0 ? g.moveTo(X(x), Z(z)) : g.lineTo(X(x), Z(z))));
        g.closePath();
      }
      g.fillStyle = style;
      g.fill("evenodd");
    }
  };
  const fp = cov.floorplan;
  fill(fp.boundary, "#8a837b");
  fill(fp.walkable.length ? fp.walkable : fp.boundary, "#fbfaf6");
  fill(fp.obstacle, "#8a837b");

  // The coverage grid over the floor.
  const cell = cov.cell_m;
  cov.values.forEach((row, i) =>
    row.forEach((v, j) => {
      if (v < 0) return;
      g.fillStyle = v === 0 ? CELL_COLOURS.none : v < 0.5 ? CELL_COLOURS.few : CELL_COLOURS.many;
      const x = cov.origin[0] + j * cell, z = cov.origin[1] + i * cell;
      g.fillRect(X(x), Z(z), cell * s + 0.5, cell * s + 0.5);
    }),
  );
  // Never seen by a camera: hatched as on the minimap, over the grid.
  fill(fp.unknown, unknownPattern(g, dpr));
  for (const poly of fp.boundary) {
    g.beginPath();
    poly[0].forEach(([x, z], i) => (i === 0 ? g.moveTo(X(x), Z(z)) : g.lineTo(X(x), Z(z))));
    g.closePath();
    g.strokeStyle = "#2b2b2b"; g.lineWidth = 2; g.stroke();
  }

  // Cameras: the map's in grey, then the contributor's in blue on top.
  for (const mine of [false, true]) {
    for (const cam of cov.cameras) {
      if (cam.mine !== mine) continue;
      const cx = X(cam.x), cz = Z(cam.z), h = (cam.heading_deg * Math.PI) / 180;
      const len = mine ? 11 : 8;
      g.strokeStyle = mine ? "#0b4f9c" : "#5d6673";
      g.lineWidth = mine ? 2 : 1.25;
      g.beginPath(); g.moveTo(cx, cz); g.lineTo(cx + Math.cos(h) * len, cz + Math.sin(h) * len); g.stroke();
      g.fillStyle = g.strokeStyle;
      g.beginPath(); g.arc(cx, cz, mine ? 3 : 2.2, 0, 2 * Math.PI); g.fill();
    }
  }

  // Numbered markers: where to photograph next (red: photos that did not join).
  let drawnMarkers = 0;
  g.font = "bold 13px system-ui, sans-serif";
  g.textAlign = "center";
  g.textBaseline = "middle";
  for (const m of markers) {
    if (m.x === undefined || m.z === undefined) continue;
    const mx = X(m.x), mz = Z(m.z);
    g.fillStyle = m.kind === "not_joined" ? "#b3261e" : "#5b2a86";
    g.strokeStyle = "#fff"; g.lineWidth = 2.5;
    g.beginPath(); g.arc(mx, mz, 11, 0, 2 * Math.PI); g.fill(); g.stroke();
    g.fillStyle = "#fff";
    g.fillText(String(m.marker), mx, mz + 0.5);
    drawnMarkers++;
  }
  g.textAlign = "start";
  g.textBaseline = "alphabetic";
  // A one-metre bar.
  g.font = "12px system-ui, sans-serif";
  g.fillStyle = "rgba(255, 255, 255, 0.85)";
  g.fillRect(4, 4, s + 40, 20);
  g.strokeStyle = "#1b1f24"; g.lineWidth = 3;
  g.beginPath(); g.moveTo(10, 14); g.lineTo(10 + s, 14); g.stroke();
  g.fillStyle = "#1b1f24"; g.fillText("1 m", 14 + s, 18);

  c.dataset.view = [ox, oz, s, xmin, zmin].map((v) => v.toFixed(4)).join(",");
  c.dataset.drawn = ["plan", "cells", cov.cameras.length ? "cameras" : "", drawnMarkers ? "markers" : ""]
    .filter(Boolean).join(" ");
  c.dataset.markers = String(drawnMarkers);
  c.dataset.mine = String(cov.cameras.filter((k) => k.mine).length);
}
