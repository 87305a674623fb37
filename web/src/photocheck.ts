// A cheap look at each contributor photo on the phone, before it is queued: brightness,
// sharpness and texture on a 320 px copy, and how much it shares with the photo before
// (corners matched on a 160 px copy, kept when one zoom-and-shift explains them: a turn
// shifts the view, a step forward zooms it). A hint asks for a better photo next time;
// the photo itself is kept, and the server has the last word.
//
// Thresholds, measured in Chromium on the rendered small scene (46 photos of a loop, a
// photo every 0.6-0.95 m and every 15 degrees of turn) and its query photos:
// - brightness (mean grey / 255): mapping photos 0.41-0.82, the "lighting" queries
//   0.22-0.26: below 0.2 is too dark, above 0.93 washed out;
// - texture (standard deviation of the grey levels): mapping photos 39-67, a plain wall 2-4:
//   below 8 there is nothing to recognise;
// - sharpness (variance of the 4-neighbour Laplacian at 320 px over the same at 160 px: a
//   blurred photo has lost its finest detail, whatever it shows): mapping photos 0.54-0.85,
//   the strongly blurred queries 0.25 and 0.33 (a mildly blurred one 0.55): below 0.45 is
//   blurred;
// - overlap (corner matches, mutual and passing the 0.8 ratio test, within 4 px of one
//   zoom-and-shift): consecutive mapping photos 3-60, median 31 (one pair 3, the next
//   lowest 10); photos 60 degrees or more apart median 2; an unrelated room at most 2:
//   below 5 the turn (or the step) was too large.

export const LIMITS = { dark: 0.2, bright: 0.93, plain: 8, blurred: 0.45, overlap: 5 };

const WORK_W = 320;
const FEAT_W = 160;
const MAX_FEATURES = 200;
const R = 4; // descriptor patch radius: 9 x 9 grey levels
const D = (2 * R + 1) ** 2;

/** Corners of a photo and their patch descriptors (mean 0, length 1). */
export interface Features {
  n: number;
  xy: Float32Array;
  desc: Float32Array;
}

export interface Checked {
  brightness: number;
  sharpness: number;
  texture: number;
  features: Features;
  thumb: string; // data URL, 96 px wide
}

async function bitmap(file: Blob, width: number): Promise<ImageBitmap> {
  try {
    return await createImageBitmap(file, { resizeWidth: width, resizeQuality: "medium" });
  } catch {
    return await createImageBitmap(file); // no resize options (older Safari)
  }
}

function draw(bm: ImageBitmap, w: number): [CanvasRenderingContext2D, number, HTMLCanvasElement] {
  const h = Math.max(8, Math.round((bm.height * w) / bm.width));
  const c = document.createElement("canvas");
  c.width = w;
  c.height = h;
  const g = c.getContext("2d", { willReadFrequently: true });
  if (!g) throw new Error("no 2D canvas");
  g.drawImage(bm, 0, 0, w, h);
  return [g, h, c];
}

function grayOf(g: CanvasRenderingContext2D, w: number, h: number): Float32Array {
  const px = g.getImageData(0, 0, w, h).data;
  const out = new Float32Array(w * h);
  for (let i = 0, j = 0; i < out.length; i++, j += 4) out[i] = 0.299 * px[j] + 0.587 * px[j + 1] + 0.114 * px[j + 2];
  return out;
}

function laplacianVariance(a: Float32Array, w: number, h: number): number {
  let s = 0, q = 0, n = 0;
  for (let y = 1; y < h - 1; y++) {
    for (let x = 1; x < w - 1; x++) {
      const i = y * w + x;
      const l = a[i - 1] + a[i + 1] + a[i - w] + a[i + w] - 4 * a[i];
      s += l; q += l * l; n++;
    }
  }
  return n ? q / n - (s / n) ** 2 : 0;
}

function halve(a: Float32Array, w: number, h: number): [Float32Array, number, number] {
  const w2 = w >> 1, h2 = h >> 1;
  const out = new Float32Array(w2 * h2);
  for (let y = 0; y < h2; y++) {
    for (let x = 0; x < w2; x++) {
      const i = 2 * y * w + 2 * x;
      out[y * w2 + x] = (a[i] + a[i + 1] + a[i + w] + a[i + w + 1]) / 4;
    }
  }
  return [out, w2, h2];
}

/** Shi-Tomasi corners (the strongest, 5 x 5 local maxima) of a grey image, each with its
 * 9 x 9 patch of the lightly smoothed image as descriptor. */
export function features(raw: Float32Array, w: number, h: number, maxN = MAX_FEATURES): Features {
  const im = new Float32Array(w * h);
  for (let y = 1; y < h - 1; y++) {
    for (let x = 1; x < w - 1; x++) {
      let s = 0;
      for (let a = -1; a <= 1; a++) for (let b = -1; b <= 1; b++) s += raw[(y + a) * w + x + b];
      im[y * w + x] = s / 9;
    }
  }
  const ix = new Float32Array(w * h), iy = new Float32Array(w * h);
  for (let y = 1; y < h - 1; y++) {
    for (let x = 1; x < w - 1; x++) {
      const i = y * w + x;
      ix[i] = (im[i + 1] - im[i - 1]) / 2;
      iy[i] = (im[i + w] - im[i - w]) / 2;
    }
  }
  const m = R + 3;
  const score = new Float32Array(w * h);
  for (let y = m; y < h - m; y++) {
    for (let x = m; x < w - m; x++) {
      let a = 0, b = 0, c = 0;
      for (let u = -2; u <= 2; u++) {
        for (let v = -2; v <= 2; v++) {
          const i = (y + u) * w + x + v;
          a += ix[i] * ix[i]; b += ix[i] * iy[i]; c += iy[i] * iy[i];
        }
      }
      score[y * w + x] = (a + c) / 2 - Math.sqrt(((a - c) / 2) ** 2 + b * b); // smaller eigenvalue
    }
  }
  const cand: [number, number][] = [];
  for (let y = m; y < h - m; y++) {
    for (let x = m; x < w - m; x++) {
      const i = y * w + x, r = score[i];
      if (r <= 0) continue;
      let peak = true;
      for (let u = -2; u <= 2 && peak; u++) for (let v = -2; v <= 2; v++) if ((u || v) && score[(y + u) * w + x + v] > r) { peak = false; break; }
      if (peak) cand.push([r, i]);
    }
  }
  cand.sort((p, q) => q[0] - p[0]);
  const n = Math.min(maxN, cand.length);
  const xy = new Float32Array(2 * n), desc = new Float32Array(n * D);
  for (let k = 0; k < n; k++) {
    const i = cand[k][1], x = i % w, y = (i - x) / w, o = k * D;
    xy[2 * k] = x; xy[2 * k + 1] = y;
    let t = 0, s = 0;
    for (let u = -R; u <= R; u++) for (let v = -R; v <= R; v++) { desc[o + t] = im[(y + u) * w + x + v]; s += desc[o + t++]; }
    let q = 0;
    for (t = 0; t < D; t++) { desc[o + t] -= s / D; q += desc[o + t] ** 2; }
    q = Math.sqrt(q) || 1;
    for (t = 0; t < D; t++) desc[o + t] /= q;
  }
  return { n, xy, desc };
}

function nearest(X: Features, Y: Features, ratio: number): Int32Array {
  const out = new Int32Array(X.n).fill(-1);
  for (let i = 0; i < X.n; i++) {
    let b1 = -2, b2 = -2, j1 = -1;
    for (let j = 0; j < Y.n; j++) {
      let s = 0;
      for (let t = 0; t < D; t++) s += X.desc[i * D + t] * Y.desc[j * D + t];
      if (s > b1) { b2 = b1; b1 = s; j1 = j; } else if (s > b2) b2 = s;
    }
    const d1 = Math.sqrt(Math.max(0, 2 - 2 * b1)), d2 = Math.sqrt(Math.max(0, 2 - 2 * b2));
    if (d1 < ratio * d2) out[i] = j1;
  }
  return out;
}

/** How many corners two photos share: mutual nearest neighbours passing the ratio test that
 * one zoom-and-shift (x' = s x + tx, y' = s y + ty; s in 0.7..1.6) explains within 4 px. */
export function overlap(A: Features, B: Features): number {
  const ab = nearest(A, B, 0.8), ba = nearest(B, A, 0.8);
  const m: [number, number, number, number][] = [];
  for (let i = 0; i < A.n; i++) {
    const j = ab[i];
    if (j >= 0 && ba[j] === i) m.push([A.xy[2 * i], A.xy[2 * i + 1], B.xy[2 * j], B.xy[2 * j + 1]]);
  }
  if (m.length < 2) return m.length;
  let best = 1, seed = 12345;
  const rnd = () => (seed = (seed * 1103515245 + 12345) & 0x7fffffff) / 0x7fffffff;
  for (let it = 0; it < 200; it++) {
    const a = m[Math.floor(rnd() * m.length)], b = m[Math.floor(rnd() * m.length)];
    const dA = Math.hypot(a[0] - b[0], a[1] - b[1]);
    if (dA < 5) continue;
    const s = Math.hypot(a[2] - b[2], a[3] - b[3]) / dA;
    if (s < 0.7 || s > 1.6) continue;
    const tx = a[2] - s * a[0], ty = a[3] - s * a[1];
    let k = 0;
    for (const q of m) if (Math.hypot(s * q[0] + tx - q[2], s * q[1] + ty - q[3]) <= 4) k++;
    best = Math.max(best, k);
  }
  return best;
}

/** The photo's measures and its corners; throws when the browser cannot decode it. */
export async function checkPhoto(file: Blob): Promise<Checked> {
  const bm = await bitmap(file, WORK_W);
  try {
    const [g, h] = draw(bm, WORK_W);
    const gray = grayOf(g, WORK_W, h);
    let sum = 0;
    for (const v of gray) sum += v;
    const mean = sum / gray.length;
    let varG = 0;
    for (const v of gray) varG += (v - mean) ** 2;
    varG /= gray.length;
    const [half, w2, h2] = halve(gray, WORK_W, h);
    const fine = laplacianVariance(gray, WORK_W, h), coarse = laplacianVariance(half, w2, h2);
    const [fg, fh] = draw(bm, FEAT_W);
    const [, , tc] = draw(bm, 96);
    return {
      brightness: mean / 255,
      sharpness: coarse > 1e-6 ? fine / coarse : 0,
      texture: Math.sqrt(varG),
      features: features(grayOf(fg, FEAT_W, fh), FEAT_W, fh),
      thumb: tc.toDataURL("image/jpeg", 0.7),
    };
  } finally {
    bm.close();
  }
}

export type Hint = "dark" | "bright" | "blurred" | "plain" | "turn" | "unreadable";

export const HINT_TEXT: Record<Hint, string> = {
  dark: "Too dark: turn the lights on, or take it nearer a lamp.",
  bright: "Too bright: do not point at a window or a lamp.",
  blurred: "Blurred: hold the phone still while it takes the photo.",
  plain: "Nothing to recognise (a plain surface): aim at shelves, posters, doors.",
  turn: "Turn more slowly (or take smaller steps): this photo shares little with the one before.",
  unreadable: "This file could not be read as a photo.",
};

export const HINT_SHORT: Record<Hint, string> = {
  dark: "too dark", bright: "too bright", blurred: "blurred", plain: "plain",
  turn: "turn more slowly", unreadable: "unreadable",
};

export interface Measures {
  brightness: number;
  sharpness: number;
  texture: number;
  overlap: number | null; // corners shared with the photo before, when there is one
}

/** The hints of one photo, given the corners of the one taken before it (same step). */
export function hintsFor(c: Checked, prev: Features | null): [Hint[], Measures] {
  const out: Hint[] = [];
  if (c.brightness < LIMITS.dark) out.push("dark");
  else if (c.brightness > LIMITS.bright) out.push("bright");
  if (c.texture < LIMITS.plain) out.push("plain");
  else if (c.sharpness < LIMITS.blurred) out.push("blurred");
  const ov = prev ? overlap(prev, c.features) : null;
  if (ov !== null && ov < LIMITS.overlap) out.push("turn");
  const r = (v: number) => Math.round(v * 1000) / 1000;
  return [out, { brightness: r(c.brightness), sharpness: r(c.sharpness), texture: r(c.texture), overlap: ov }];
}
