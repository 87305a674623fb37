// The JSON API of DESIGN.md, typed as this client uses it, with timeouts and messages a
// person on a phone can act on.

import { queryPhoto } from "./photo";

export type Vec3 = [number, number, number];

export interface Located {
  found: true;
  position: Vec3;
  heading_deg: number;
  inliers: number;
  map_version: string;
  elapsed_ms: number;
  /** The floor (0 = the lowest; docs/navigation.md "Floors"); older services omit it. */
  level?: number;
}
export interface NotFound {
  found: false;
  reason: string;
}
export type LocalizeAnswer = Located | NotFound;

export interface Poi {
  id: string;
  name: string;
  position: Vec3;
}

export type Action =
  | "start" | "left" | "right" | "slight_left" | "slight_right" | "straight" | "around" | "arrive"
  // A change of floor, at the foot of the stairs or at the lift (maps of several floors).
  | "stairs_up" | "stairs_down" | "lift";

export interface Instruction {
  action: Action;
  text: string;
  distance_m: number;
  position: Vec3;
  image_url: string | null;
  level?: number; // the floor of `position` (absent: 0)
}

export interface Route {
  length_m: number;
  path: Vec3[];
  instructions: Instruction[];
  minimap_url: string;
  map_version?: string;
  /** Maps of several floors: one top view per floor walked, in order. */
  minimap_urls?: { level: number; url: string }[];
  /** An accessible route was asked for (`avoid`) and none exists: this one uses it. */
  avoid_failed?: boolean;
  reason?: string;
}

export type Endpoint = { position: Vec3 } | { poi: string };

export interface Feature {
  type: "Feature";
  // level: the floor the feature is on (0 = the lowest; older plans lack it: 0).
  properties: { kind?: string; level?: number; [k: string]: unknown };
  geometry: { type: "Polygon" | "MultiPolygon" | string; coordinates: unknown };
}
export interface FloorPlan {
  type: "FeatureCollection";
  features: Feature[];
  // A map of several floors: each level's floor height (m), among its plan statistics.
  properties?: { levels?: { level: number; floor_y?: number }[]; [k: string]: unknown };
}

/** An error whose message is meant for the user; `retry` says whether trying again may help. */
export class ApiError extends Error {
  constructor(message: string, readonly status: number | null, readonly retry: boolean) {
    super(message);
  }
}

function detail(body: unknown): string | null {
  if (body && typeof body === "object" && "detail" in body) {
    const d = (body as { detail: unknown }).detail;
    if (typeof d === "string") return d;
    if (Array.isArray(d)) return d.map((e) => (e && typeof e === "object" && "msg" in e ? String(e.msg) : String(e))).join("; ");
  }
  return null;
}

// The API key, when the services want one (INDOORNAV_API_KEY): it comes in the link's
// fragment (/app/?map=lib#key=...), which a browser never sends to a server, and is held
// in memory only, like everything else this page knows.
const apiKey = new URLSearchParams(location.hash.slice(1)).get("key");

/** fetch + JSON with a deadline. `onSlow` fires once when the answer takes longer than usual. */
export async function request<T>(
  url: string,
  init: RequestInit & { timeoutMs?: number; onSlow?: () => void; slowMs?: number } = {},
): Promise<T> {
  const { timeoutMs = 30_000, onSlow, slowMs = 6_000, ...rest } = init;
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), timeoutMs);
  const slow = onSlow ? setTimeout(onSlow, slowMs) : undefined;
  let r: Response;
  try {
    // no-store: nothing about the user (photos, positions) stays in the browser's cache.
    const headers = new Headers(rest.headers);
    if (apiKey) headers.set("X-API-Key", apiKey);
    r = await fetch(url, { ...rest, headers, signal: ctl.signal, cache: "no-store", credentials: "omit" });
  } catch (e) {
    if (ctl.signal.aborted) {
      throw new ApiError(`The server did not answer within ${Math.round(timeoutMs / 1000)} s. Try again.`, null, true);
    }
    throw new ApiError("Could not reach the server. Check your connection and try again.", null, true);
  } finally {
    clearTimeout(timer);
    if (slow !== undefined) clearTimeout(slow);
  }
  let body: unknown = null;
  try {
    body = await r.json();
  } catch {
    body = null;
  }
  if (!r.ok) {
    const d = detail(body);
    if (r.status === 503) {
      throw new ApiError(`The service is busy or not ready${d ? `: ${d}` : ""}. Try again in a moment.`, 503, true);
    }
    if (r.status === 401 || r.status === 403) {
      throw new ApiError(
        apiKey
          ? "This link's key is not accepted here. Ask the building's operator for a new link."
          : "This service needs a key: open the link the building's operator gave you (it carries the key).",
        r.status,
        false,
      );
    }
    if (r.status === 429) {
      throw new ApiError("Too many photos in a short time. Wait a moment and try again.", 429, true);
    }
    if (r.status >= 500) {
      throw new ApiError(`The server failed (${r.status}). Try again.`, r.status, true);
    }
    throw new ApiError(d ?? `The request was refused (${r.status}).`, r.status, false);
  }
  if (body === null) throw new ApiError("The server sent an unreadable answer. Try again.", r.status, true);
  return body as T;
}

const enc = encodeURIComponent;

export const api = {
  maps: () => request<{ maps: string[] }>("/v1/maps", { timeoutMs: 15_000 }),
  pois: (map: string) => request<{ pois: Poi[] }>(`/v1/maps/${enc(map)}/pois`, { timeoutMs: 15_000 }),
  floorplan: (map: string) => request<FloorPlan>(`/v1/maps/${enc(map)}/floorplan.geojson`, { timeoutMs: 20_000 }),
  async localize(map: string, photo: File, onSlow: () => void): Promise<LocalizeAnswer> {
    // A copy of at most 1600 px (a few hundred KB, not several MB), with the original's
    // EXIF focal length as a form field since the copy has no EXIF (photo.ts). The
    // deadline still allows a slow uplink.
    const q = await queryPhoto(photo);
    const fd = new FormData();
    fd.append("image", q.blob, q.name);
    if (q.focal35mm !== null) fd.append("focal_35mm", String(q.focal35mm));
    return request<LocalizeAnswer>(`/v1/maps/${enc(map)}/localize`, {
      method: "POST", body: fd, timeoutMs: 90_000, onSlow,
    });
  },
  route(map: string, from: Endpoint, to: Endpoint, heading?: number, avoid: string[] = []): Promise<Route> {
    const body: Record<string, unknown> = { from, to };
    if (heading !== undefined) body.heading_deg = heading;
    // Only when asked (the accessible-route option): a one-floor map's body stays as it was.
    if (avoid.length) body.avoid = avoid;
    return request<Route>(`/v1/maps/${enc(map)}/route`, {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
      timeoutMs: 30_000,
    });
  },
};
