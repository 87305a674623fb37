// Contributor mode (/app/?map=MAP&contribute#token=UPLOAD_TOKEN): photograph a building on
// the capture protocol, with live counts and hints; the photos wait on the phone
// (photoqueue.ts) and go up in a resumable upload session, surviving a lost connection or
// a reload; then the job's progress while the map builds, and the feedback: how many
// photos joined, which did not and why, where views are thin, what to photograph next.
//
// The upload token comes in the link's fragment (never sent to a server by the browser)
// or is typed in; it is held in memory only, like the API key of the other pages.

import { ApiError, request } from "./api";
import { type Coverage, type Marker, drawCoverage } from "./coverage";
import { checkPhoto, type Features, HINT_SHORT, HINT_TEXT, type Hint, hintsFor, type Measures } from "./photocheck";
import { type Mode, type QueuedPhoto, queue, type Run } from "./photoqueue";

// --- the protocol ----------------------------------------------------------------------

export const PHASES = [
  {
    title: "Loop one way",
    text: "Walk once around the room, about 1.5 m from the walls, photographing what is ahead of you: a photo every step (0.6–1 m).",
    tips: [
      "At a corner, turn slowly: a photo every 15° of turn, about 6 for a right angle.",
      "Hold the phone upright and still, at the same zoom.",
      "Each photo should show most of what the one before showed.",
    ],
  },
  {
    title: "Back the other way",
    text: "Walk the same loop once more in the other direction, photographing ahead of you as before.",
    tips: [
      "The shelves seen from the other side are what joins the map together.",
      "A photo every step, and every 15° when you turn.",
    ],
  },
  {
    title: "The aisles",
    text: "Walk up and down each aisle between the furniture, a photo every step; at its ends turn slowly, a photo every 15°.",
    tips: [
      "Start each aisle from a place you photographed on the loop.",
      "No aisles here? Skip this step and upload.",
    ],
  },
];

// --- the API of the upload session ---------------------------------------------------

interface UploadCreated { upload_id: string; part_bytes: number; max_photo_bytes: number }
interface PhotoRefused { name: string; status: number; reason: string }
interface UploadListing {
  upload_id: string;
  state: "open" | "committing" | "committed";
  photos: string[];
  partial: { name: string; received: number }[];
  refused: PhotoRefused[];
  part_bytes: number;
  job_id: string | null;
}
interface PhotoAnswer { name: string; stored: boolean; received: number; total: number | null }
interface Committed { job_id: string; photos: number; refused: PhotoRefused[]; warnings: string[] }
interface Job {
  state: "queued" | "running" | "succeeded" | "failed";
  stage: string;
  progress: number;
  log: string[];
  error: string | null;
}
interface Feedback {
  state: Job["state"];
  error: string | null;
  version: string | null;
  photos_sent: number;
  photos_joined: number;
  joined: string[];
  not_joined: { name: string; reason: string }[];
  coverage: (Coverage & { median_directions: number }) | null;
  thin: (Marker & { directions?: number; never?: boolean; first?: string; last?: string; count?: number })[];
  next: string[];
}

const enc = encodeURIComponent;

const C = {
  map: "",
  token: new URLSearchParams(location.hash.slice(1)).get("token"),
  run: null as Run | null,
  photos: [] as QueuedPhoto[],
  uploading: false,
  following: false,
  wake: null as (() => void) | null,
  lastBatch: [] as QueuedPhoto[],
  checking: false,
  prev: null as { phase: number; features: Features } | null, // the last photo's corners
};

async function call<T>(url: string, init: RequestInit & { timeoutMs?: number } = {}): Promise<T> {
  const headers = new Headers(init.headers);
  if (C.token) headers.set("Authorization", `Bearer ${C.token}`);
  try {
    return await request<T>(url, { timeoutMs: 60_000, ...init, headers });
  } catch (e) {
    if (e instanceof ApiError && (e.status === 401 || e.status === 403)) {
      throw new ApiError(
        "The upload token is not accepted here: open the contributor link the building's operator gave you, or type the token again.",
        e.status, false,
      );
    }
    throw e;
  }
}

const base = (run: Run) => `/v1/maps/${enc(run.map)}/uploads/${run.uploadId}`;

const capi = {
  mapInfo: (map: string) => call<{ current_version: string | null }>(`/v1/maps/${enc(map)}`, { timeoutMs: 20_000 }),
  create: (map: string) => call<UploadCreated>(`/v1/maps/${enc(map)}/uploads`, { method: "POST" }),
  listing: (run: Run) => call<UploadListing>(base(run)),
  put: (run: Run, p: QueuedPhoto, body: Blob, range?: string) => {
    const headers: Record<string, string> = { "Content-Type": p.type };
    if (range) headers["Content-Range"] = range;
    return call<PhotoAnswer>(`${base(run)}/photos/${enc(p.name)}`, { method: "PUT", body, headers, timeoutMs: 90_000 });
  },
  commit: (run: Run) => call<Committed>(`${base(run)}/commit`, {
    method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(run.gcp ? { mode: run.mode, gcp: run.gcp } : { mode: run.mode }),
  }),
  job: (id: string) => call<Job>(`/v1/jobs/${enc(id)}`, { timeoutMs: 20_000 }),
  feedback: (run: Run) => call<Feedback>(`${base(run)}/feedback`, { timeoutMs: 60_000 }),
};

// --- page helpers ----------------------------------------------------------------------

const $ = <T extends HTMLElement = HTMLElement>(id: string): T => {
  const el = document.getElementById(id);
  if (!el) throw new Error(`missing #${id}`);
  return el as T;
};

function el<K extends keyof HTMLElementTagNameMap>(tag: K, text?: string, cls?: string): HTMLElementTagNameMap[K] {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (cls) e.className = cls;
  return e;
}

type CScreen = "contribute" | "capture" | "upload" | "feedback";

function showC(screen: CScreen): void {
  for (const s of document.querySelectorAll<HTMLElement>("main > section.screen")) s.hidden = s.id !== `screen-${screen}`;
  document.body.dataset.screen = screen;
  $(`h-${screen}`).focus({ preventScroll: true });
  window.scrollTo(0, 0);
}

function status(text: string | null, kind: "busy" | "error" | "info" = "info"): void {
  const s = $("status");
  s.replaceChildren();
  if (text === null) {
    s.hidden = true;
    delete s.dataset.kind;
    return;
  }
  s.hidden = false;
  s.dataset.kind = kind;
  s.className = `status${kind === "error" ? " error" : ""}`;
  if (kind === "busy") {
    const sp = el("span", undefined, "spinner");
    sp.setAttribute("aria-hidden", "true");
    s.append(sp);
  }
  s.append(document.createTextNode(text));
}

function errText(e: unknown): string {
  return e instanceof ApiError ? e.message : `Something went wrong: ${String(e)}`;
}

function mb(n: number): string {
  return n < 1e6 ? `${Math.round(n / 1e3)} kB` : `${(n / 1e6).toFixed(1)} MB`;
}

function sleep(ms: number): Promise<void> {
  return new Promise((ok) => setTimeout(ok, ms));
}

/** Wait `ms`, or less: the connection coming back or "Try now" ends the wait. */
function pause(ms: number): Promise<void> {
  return new Promise((ok) => {
    const end = () => {
      clearTimeout(t);
      window.removeEventListener("online", end);
      C.wake = null;
      ok();
    };
    const t = setTimeout(end, ms);
    window.addEventListener("online", end);
    C.wake = end;
  });
}

// --- entry -----------------------------------------------------------------------------

/** Whether the link asks for contributor mode (`?contribute`). */
export function contributeRequested(): boolean {
  return new URLSearchParams(location.search).has("contribute");
}

/** The "photograph this building" link of the locate page goes to this map's contributor mode. */
export function wireContributeLink(): void {
  const a = document.getElementById("contribute-link") as HTMLAnchorElement | null;
  if (!a || a.dataset.wired) return;
  a.dataset.wired = "1";
  a.addEventListener("click", (e) => {
    e.preventDefault();
    const map = document.body.dataset.map ?? "";
    location.href = `?${map ? `map=${enc(map)}&` : ""}contribute${location.hash}`;
  });
}

export async function startContribute(): Promise<void> {
  document.body.dataset.mode = "contribute";
  document.title = "indoornav · photograph this building";
  // The app shell from the cache when the page is opened again without a connection: the
  // photos waiting in IndexedDB are shown, and go up when it is back.
  if ("serviceWorker" in navigator && window.isSecureContext) {
    navigator.serviceWorker.register("sw.js", { scope: "./" }).catch(() => {});
  }
  wire();
  C.map = new URLSearchParams(location.search).get("map") ?? "";
  ($("c-map") as HTMLInputElement).value = C.map;
  $("c-token-field").hidden = !!C.token;
  $("c-token-ok").hidden = !C.token;
  if (C.map) {
    document.body.dataset.map = C.map;
    C.run = await queue.run(C.map);
    C.photos = C.run ? await queue.photos(C.map) : [];
  }
  if (C.run) return resume();
  await intro();
}

async function resume(): Promise<void> {
  const run = C.run;
  if (!run) return intro();
  if (!C.token) {
    // Reloaded from a link without the token: ask for it, the photos wait.
    $("c-resume").hidden = false;
    $("c-resume").textContent = `${C.photos.length} photos of “${run.map}” wait on this phone. Type the upload token to go on.`;
    $("c-start").textContent = "Go on";
    return intro(false);
  }
  if (run.state === "capturing") {
    renderCapture();
    showC("capture");
  } else if (run.state === "uploading") {
    showC("upload");
    renderUpload();
    void uploadLoop();
  } else {
    showC("upload");
    renderUpload();
    void followJob();
  }
}

async function intro(pickMode = true): Promise<void> {
  showC("contribute");
  status(null);
  if (pickMode) await suggestMode();
}

/** Grow a map that is published, build one that is not. */
async function suggestMode(): Promise<void> {
  const map = ($("c-map") as HTMLInputElement).value.trim();
  if (!map || !C.token) return;
  try {
    const m = await capi.mapInfo(map);
    setMode(m.current_version ? "grow" : "build");
    $("c-mode-note").textContent = m.current_version
      ? `“${map}” has a map (version ${m.current_version}): your photos are added to it.`
      : `“${map}” has no map yet: your photos build it.`;
  } catch (e) {
    if (e instanceof ApiError && e.status === 404) {
      setMode("build");
      $("c-mode-note").textContent = `“${map}” has no map yet: your photos build it.`;
    } else {
      $("c-mode-note").textContent = errText(e);
    }
  }
}

function setMode(mode: Mode): void {
  for (const r of document.querySelectorAll<HTMLInputElement>("input[name='c-mode']")) r.checked = r.value === mode;
}

function chosenMode(): Mode {
  return document.querySelector<HTMLInputElement>("input[name='c-mode']:checked")?.value === "build" ? "build" : "grow";
}

async function begin(): Promise<void> {
  const map = ($("c-map") as HTMLInputElement).value.trim();
  const typed = ($("c-token") as HTMLInputElement).value.trim();
  if (typed) C.token = typed;
  if (!map) return status("Name the map (the building) first.", "error");
  if (!C.token) return status("The upload token is needed: it is in the contributor link, or ask the building's operator.", "error");
  if (C.run && C.run.map === map) return resume(); // photos waiting: go on with them
  C.map = map;
  document.body.dataset.map = map;
  const old = await queue.run(map);
  if (old) {
    C.run = old;
    C.photos = await queue.photos(map);
    return resume();
  }
  const gcpFile = ($("c-gcp") as HTMLInputElement).files?.[0];
  C.run = {
    map, mode: chosenMode(), prefix: randomPrefix(), seq: 0, phase: 0, state: "capturing",
    createdAt: Date.now(), uploadId: null, partBytes: 1 << 20, jobId: null,
    gcp: gcpFile ? await gcpFile.text() : null,
  };
  C.photos = [];
  await queue.saveRun(C.run);
  status(null);
  renderCapture();
  showC("capture");
}

function randomPrefix(): string {
  const b = crypto.getRandomValues(new Uint8Array(3));
  return [...b].map((x) => x.toString(16).padStart(2, "0")).join("");
}

// --- capture ---------------------------------------------------------------------------

const SUFFIXES = [".jpg", ".jpeg", ".png", ".heic", ".heif"];

function suffixOf(f: File): string {
  const m = /\.[A-Za-z0-9]+$/.exec(f.name);
  const s = m ? m[0].toLowerCase() : "";
  if (SUFFIXES.includes(s)) return s;
  return f.type === "image/png" ? ".png" : f.type === "image/heic" ? ".heic" : ".jpg";
}

function typeOf(f: File, suffix: string): string {
  if (f.type) return f.type;
  return suffix === ".png" ? "image/png" : suffix === ".heic" || suffix === ".heif" ? "image/heic" : "image/jpeg";
}

async function addFiles(files: File[]): Promise<void> {
  const run = C.run;
  if (!run || C.checking) return;
  C.checking = true;
  // Capture order: when each photo was taken, then its name (the upload's order).
  files.sort((a, b) => a.lastModified - b.lastModified || a.name.localeCompare(b.name));
  const batch: QueuedPhoto[] = [];
  try {
    for (const [i, f] of files.entries()) {
      status(`Checking photo ${i + 1} of ${files.length}…`, "busy");
      const prev = await previousFeatures(run.phase);
      let hints: Hint[] = [];
      let measures: Measures | Record<string, never> = {};
      let thumb = "";
      try {
        const c = await checkPhoto(f);
        [hints, measures] = hintsFor(c, prev);
        thumb = c.thumb;
        C.prev = { phase: run.phase, features: c.features };
      } catch {
        hints = ["unreadable"];
      }
      run.seq += 1;
      const suffix = suffixOf(f);
      const photo: QueuedPhoto = {
        name: `${run.prefix}-${String(run.seq).padStart(4, "0")}${suffix}`,
        map: run.map, seq: run.seq, phase: run.phase, original: f.name, type: typeOf(f, suffix),
        size: f.size, blob: f, thumb, hints, measures: { ...measures }, state: "queued", reason: null,
      };
      await queue.add(run, photo);
      C.photos.push(photo);
      batch.push(photo);
      renderCapture(batch);
    }
    status(null);
  } catch (e) {
    status(`The photos could not be kept on this phone (${String(e)}). Free some space and try again.`, "error");
  } finally {
    C.checking = false;
    C.lastBatch = batch;
    renderCapture(batch);
  }
}

/** The corners of the last readable photo of this step (after a reload: from its blob). */
async function previousFeatures(phase: number): Promise<Features | null> {
  if (C.prev) return C.prev.phase === phase ? C.prev.features : null;
  const last = [...C.photos].reverse().find((p) => p.phase === phase);
  if (!last?.blob || last.hints.includes("unreadable")) return null;
  try {
    const c = await checkPhoto(last.blob);
    C.prev = { phase, features: c.features };
    return c.features;
  } catch {
    return null;
  }
}

function renderCapture(batch: QueuedPhoto[] = C.lastBatch): void {
  const run = C.run;
  if (!run) return;
  const ph = PHASES[run.phase];
  $("c-phase-n").textContent = String(run.phase + 1);
  $("c-phase-title").textContent = ph.title;
  $("c-phase-text").textContent = ph.text;
  $("c-phase-tips").replaceChildren(...ph.tips.map((t) => el("li", t)));
  const counts = PHASES.map((_, i) => C.photos.filter((p) => p.phase === i).length);
  $("c-phases").replaceChildren(
    ...PHASES.map((p, i) => {
      const li = el("li");
      li.append(el("span", p.title), el("span", `${counts[i]} photo${counts[i] === 1 ? "" : "s"}`, "n"));
      if (i === run.phase) li.setAttribute("aria-current", "step");
      li.dataset.count = String(counts[i]);
      return li;
    }),
  );
  const flagged = C.photos.filter((p) => p.hints.some((h) => h !== "turn"));
  const total = C.photos.length;
  $("c-count").textContent =
    `${counts[run.phase]} photo${counts[run.phase] === 1 ? "" : "s"} in this step, ${total} in all` +
    (flagged.length ? `; ${flagged.length} flagged` : "") + ".";
  $("c-count").dataset.total = String(total);
  $("c-count").dataset.phase = String(counts[run.phase]);

  // Hints of the last photos taken: what to do better from now on.
  const byHint = new Map<Hint, string[]>();
  for (const p of batch) for (const h of p.hints as Hint[]) byHint.set(h, [...(byHint.get(h) ?? []), `#${p.seq}`]);
  const box = $("c-hints");
  box.replaceChildren();
  box.hidden = byHint.size === 0;
  if (byHint.size) {
    box.append(el("h2", batch.length === 1 ? "About this photo" : `About these ${batch.length} photos`));
    const ul = el("ul", undefined, "tips");
    for (const [h, which] of byHint) {
      const li = el("li", HINT_TEXT[h]);
      li.dataset.hint = h;
      li.append(el("span", ` (${which.join(", ")})`, "small"));
      ul.append(li);
    }
    box.append(ul);
  }
  box.dataset.hints = [...byHint.keys()].join(" ");

  const recent = C.photos.slice(-8);
  $("c-strip").replaceChildren(
    ...recent.map((p) => {
      const li = el("li");
      if (p.thumb) {
        const img = el("img");
        img.src = p.thumb;
        img.alt = `Photo ${p.seq}${p.hints.length ? `: ${p.hints.map((h) => HINT_SHORT[h as Hint]).join(", ")}` : ""}`;
        li.append(img);
      } else li.append(el("span", "?", "nothumb"));
      li.append(el("span", `#${p.seq}`, "seq"));
      li.dataset.measures = JSON.stringify(p.measures ?? {});
      li.dataset.hints = p.hints.join(" ");
      if (p.hints.length) li.append(el("span", p.hints.map((h) => HINT_SHORT[h as Hint]).join(", "), "badge"));
      return li;
    }),
  );
  const next = $("c-next") as HTMLButtonElement;
  next.hidden = run.phase >= PHASES.length - 1;
  if (!next.hidden) next.textContent = `Next: ${PHASES[run.phase + 1].title.toLowerCase()} ›`;
  ($("c-prev") as HTMLButtonElement).hidden = run.phase === 0;
  const up = $("c-upload") as HTMLButtonElement;
  up.disabled = total === 0 || C.checking;
  up.textContent = total ? `Upload ${total} photo${total === 1 ? "" : "s"}` : "Upload";
  const drop = $("c-drop") as HTMLButtonElement;
  drop.hidden = flagged.length === 0;
  drop.textContent = `Remove the ${flagged.length} flagged photo${flagged.length === 1 ? "" : "s"}`;
}

async function setPhase(phase: number): Promise<void> {
  const run = C.run;
  if (!run) return;
  run.phase = Math.max(0, Math.min(PHASES.length - 1, phase));
  C.prev = null; // a new walk: its first photo follows none
  await queue.saveRun(run);
  C.lastBatch = [];
  renderCapture();
  $("h-capture").focus({ preventScroll: true });
  window.scrollTo(0, 0); // the new step's guidance, not the buttons it was chosen with
}

async function dropFlagged(): Promise<void> {
  const gone = C.photos.filter((p) => p.hints.some((h) => h !== "turn"));
  await queue.remove(gone.map((p) => p.name));
  C.photos = C.photos.filter((p) => !gone.includes(p));
  C.lastBatch = [];
  C.prev = null;
  renderCapture();
}

// --- upload ----------------------------------------------------------------------------

function renderUpload(sentBytes = 0): void {
  const live = C.photos.filter((p) => p.state !== "refused");
  const stored = live.filter((p) => p.state === "stored");
  const refused = C.photos.filter((p) => p.state === "refused");
  const committed = C.run?.state === "committed";
  const bytes = live.reduce((s, p) => s + p.size, 0);
  const done = stored.reduce((s, p) => s + p.size, 0) + sentBytes;
  const prog = $("u-progress") as HTMLProgressElement;
  prog.max = Math.max(1, bytes);
  prog.value = committed ? prog.max : Math.min(done, bytes);
  $("u-text").textContent = committed
    ? `All ${stored.length} photos are on the server.`
    : `${stored.length} of ${live.length} photos uploaded`;
  $("u-text").dataset.stored = String(stored.length);
  $("u-text").dataset.total = String(live.length);
  $("u-bytes").textContent = committed ? "" : `${mb(Math.min(done, bytes))} of ${mb(bytes)}`;
  const ref = $("u-refused");
  ref.hidden = refused.length === 0;
  ref.replaceChildren(
    el("h2", `${refused.length} photo${refused.length === 1 ? " was" : "s were"} refused`),
    ...refused.map((p) => el("p", `#${p.seq} (${p.original}): ${p.reason ?? ""}`, "small")),
  );
}

function problem(text: string | null, retry = true): void {
  const box = $("u-problem");
  box.hidden = text === null;
  if (text !== null) {
    $("u-problem-text").textContent = text;
    $("u-retry").hidden = !retry;
  }
}

class Resync extends Error {}

async function uploadLoop(): Promise<void> {
  if (C.uploading || !C.run) return;
  C.uploading = true;
  let delay = 2_000;
  try {
    for (;;) {
      try {
        await uploadOnce();
        problem(null);
        break;
      } catch (e) {
        if (e instanceof Resync) continue;
        const retry = !(e instanceof ApiError) || e.retry;
        const offline = navigator.onLine === false;
        const stored = C.photos.filter((p) => p.state === "stored").length;
        const live = C.photos.filter((p) => p.state !== "refused").length;
        if (e instanceof ApiError && (e.status === 401 || e.status === 403)) {
          // The token is wrong or was changed: ask for it; the photos wait.
          C.token = null;
          $("c-token-field").hidden = false;
          $("c-token-ok").hidden = true;
          $("c-resume").hidden = false;
          $("c-resume").textContent = `${errText(e)} ${live - stored} photos wait on this phone.`;
          await intro(false);
          return;
        }
        if (!retry) {
          problem(errText(e));
          status(null);
          await pause(3_600_000); // until "Try now"
          continue;
        }
        problem(
          (offline ? "You are offline. " : `${errText(e)} `) +
            `${stored} of ${live} photos are on the server; the rest wait on this phone and go up ` +
            "as soon as the connection is back (or tap Try now).",
        );
        status(null);
        await pause(delay);
        delay = Math.min(delay * 2, 30_000);
      }
    }
  } finally {
    C.uploading = false;
  }
  if (C.run?.state === "committed") void followJob();
}

async function uploadOnce(): Promise<void> {
  const run = C.run;
  if (!run) return;
  if (run.state === "committed") return;
  status("Uploading…", "busy");
  if (!run.uploadId) {
    const s = await capi.create(run.map);
    run.uploadId = s.upload_id;
    run.partBytes = s.part_bytes;
    await queue.saveRun(run);
  }
  let listing: UploadListing;
  try {
    listing = await capi.listing(run);
  } catch (e) {
    if (e instanceof ApiError && e.status === 404) {
      // The session is gone (the map was deleted and made again): a new one, all again.
      run.uploadId = null;
      for (const p of C.photos) if (p.state === "stored") { p.state = "queued"; await queue.put(p); }
      await queue.saveRun(run);
      throw new Resync();
    }
    throw e;
  }
  run.partBytes = listing.part_bytes;
  const have = new Set(listing.photos);
  for (const p of C.photos) {
    if (have.has(p.name) && p.state !== "stored") {
      p.state = "stored";
      await queue.put(p);
    }
  }
  if (listing.state === "committed" && listing.job_id) {
    await committed(listing.job_id);
    return;
  }
  const partial = new Map(listing.partial.map((x) => [x.name, x.received]));
  renderUpload();
  for (const p of C.photos) {
    if (p.state !== "queued") continue;
    if (!p.blob) {
      p.state = "refused";
      p.reason = "the photo is no longer on this phone";
      await queue.put(p);
      continue;
    }
    await sendPhoto(run, p, partial.get(p.name) ?? 0);
    renderUpload();
  }
  status("All photos are up: queueing the map's job…", "busy");
  let answer: Committed;
  try {
    answer = await capi.commit(run);
  } catch (e) {
    if (e instanceof ApiError && e.status === 409 && /no published version/.test(e.message)) {
      run.mode = "build"; // a map with no version yet: its first photos build it
      await queue.saveRun(run);
      throw new Resync();
    }
    if (e instanceof ApiError && e.status === 409) {
      await sleep(3_000);
      throw new Resync();
    }
    throw e;
  }
  await committed(answer.job_id);
}

async function sendPhoto(run: Run, p: QueuedPhoto, from: number): Promise<void> {
  const blob = p.blob as Blob;
  const total = blob.size;
  try {
    if (from === 0 && total <= run.partBytes) {
      await capi.put(run, p, blob);
    } else {
      // Larger than one request may carry: in parts, going on from what arrived.
      let at = from;
      for (;;) {
        const end = Math.min(total, at + run.partBytes);
        const a = await capi.put(run, p, blob.slice(at, end), `bytes ${at}-${end - 1}/${total}`);
        renderUpload(a.received);
        if (a.stored) break;
        at = a.received;
      }
    }
    p.state = "stored";
    p.reason = null;
  } catch (e) {
    if (!(e instanceof ApiError) || e.status === null) throw e;
    if (e.status === 409 && !/another photo/.test(e.message)) throw new Resync(); // ask what arrived
    if ([400, 409, 413, 415].includes(e.status)) {
      p.state = "refused"; // the server says why; the rest of the set goes on
      p.reason = e.message.startsWith(`${p.name}: `) ? e.message.slice(p.name.length + 2) : e.message;
    } else throw e;
  }
  await queue.put(p);
}

async function committed(jobId: string): Promise<void> {
  const run = C.run;
  if (!run) return;
  run.state = "committed";
  run.jobId = jobId;
  await queue.saveRun(run);
  // The server has them: the phone keeps only what the feedback shows.
  for (const p of C.photos) {
    if (p.blob) {
      p.blob = null;
      await queue.put(p);
    }
  }
  renderUpload();
}

// --- the job ---------------------------------------------------------------------------

const STAGES: [RegExp, string][] = [
  [/^queued$/, "Waiting for a worker"],
  [/^download$/, "Fetching your photos"],
  [/features$/, "Finding details in the photos"],
  [/retrieval$/, "Finding photos that overlap"],
  [/matching$/, "Matching photos with each other"],
  [/(mapping|grow)$/, "Placing the photos in 3D"],
  [/merging$/, "Joining the parts"],
  [/georeferencing$/, "Aligning the map"],
  [/bundle$/, "Refining the map"],
  [/^navigation$/, "Drawing the floor plan and the routes"],
  [/^publish$/, "Publishing the new map"],
  [/^done$/, "Done"],
];

function stageText(stage: string): string {
  return STAGES.find(([re]) => re.test(stage))?.[1] ?? stage;
}

async function followJob(): Promise<void> {
  const run = C.run;
  if (!run?.jobId || C.following) return;
  C.following = true;
  $("u-job").hidden = false;
  status(null);
  try {
    let job: Job | null = null;
    for (;;) {
      try {
        job = await capi.job(run.jobId);
        problem(null);
      } catch (e) {
        problem(`${errText(e)} Still waiting for the map…`, false);
        await sleep(5_000);
        continue;
      }
      const pct = Math.round(job.progress * 100);
      ($("j-progress") as HTMLProgressElement).value = job.progress;
      $("j-text").textContent =
        job.state === "succeeded" ? "The map is built." : job.state === "failed" ? "The map could not take these photos."
        : `${stageText(job.stage)}… ${pct}%`;
      $("j-text").dataset.state = job.state;
      $("j-text").dataset.stage = job.stage;
      $("j-log").textContent = job.log.length ? job.log[job.log.length - 1] : "";
      if (job.state === "succeeded" || job.state === "failed") break;
      await sleep(2_000);
    }
    await showFeedback();
  } finally {
    C.following = false;
  }
}

// --- feedback --------------------------------------------------------------------------

function plainReason(reason: string): string {
  if (reason.startsWith("refused at upload:")) return `refused when uploaded: ${reason.slice(18).trim()}`;
  if (reason.startsWith("unregistered")) return "did not match the rest of the map: too little overlap with the photos around it";
  if (reason.startsWith("too few features")) return "too plain: too little detail to recognise";
  if (reason.startsWith("corrupt") || reason.startsWith("unreadable")) return "could not be read as a photo";
  return reason;
}

async function showFeedback(): Promise<void> {
  const run = C.run;
  if (!run) return;
  let fb: Feedback;
  for (;;) {
    try {
      status("Looking at what your photos did…", "busy");
      fb = await capi.feedback(run);
      break;
    } catch (e) {
      status(`${errText(e)} Trying again…`, "error");
      await sleep(e instanceof ApiError && e.status === 409 ? 2_000 : 5_000);
    }
  }
  status(null);
  const summary = $("f-summary");
  summary.textContent =
    fb.state === "failed"
      ? `The map could not take this set: ${fb.error ?? "unknown error"}.`
      : `${fb.photos_joined} of ${fb.photos_sent} photos joined the map${fb.version ? ` (version ${fb.version})` : ""}.`;
  summary.dataset.joined = String(fb.photos_joined);
  summary.dataset.sent = String(fb.photos_sent);
  summary.dataset.state = fb.state;

  const fig = $("f-figure");
  fig.hidden = !fb.coverage;
  showC("feedback");
  if (fb.coverage) {
    const cv = $("f-coverage") as HTMLCanvasElement;
    const cov = fb.coverage;
    const draw = () => drawCoverage(cv, cov, fb.thin);
    draw();
    new ResizeObserver(draw).observe(cv);
  }
  // The server names photos as uploaded; here they are the numbers the contributor saw.
  const byName = new Map(C.photos.map((p) => [p.name, p]));
  const named = (t: string) => t.replace(/[0-9a-f]{6}-\d{4}\.[a-z]+/g, (n) => (byName.has(n) ? `#${byName.get(n)?.seq}` : n));
  $("f-next").replaceChildren(...fb.next.map((t) => el("li", named(t))));
  $("f-key-red").hidden = !fb.thin.some((t) => t.kind === "not_joined");
  $("f-key-unknown").hidden = !fb.coverage?.floorplan.unknown.length;
  const missing = $("f-missing");
  missing.replaceChildren(
    ...fb.not_joined.map((x) => {
      const li = el("li");
      const p = byName.get(x.name);
      if (p?.thumb) {
        const img = el("img");
        img.src = p.thumb;
        img.alt = "";
        li.append(img);
      }
      const t = el("div");
      t.append(el("strong", p ? `Photo #${p.seq}` : x.name), el("span", `: ${plainReason(x.reason)}`));
      if (!x.reason.startsWith("refused at upload") && plainReason(x.reason) !== x.reason) {
        t.append(el("span", ` (${x.reason})`, "small muted"));
      }
      li.append(t);
      li.dataset.name = x.name;
      return li;
    }),
  );
  $("f-missing-h").hidden = fb.not_joined.length === 0;
  $("f-all-joined").hidden = fb.not_joined.length > 0 || fb.state === "failed";
}

async function more(): Promise<void> {
  const run = C.run;
  if (!run) return;
  await queue.clear(run.map);
  C.run = { ...run, mode: "grow", prefix: randomPrefix(), seq: 0, phase: 0, state: "capturing",
            createdAt: Date.now(), uploadId: null, jobId: null, gcp: null };
  C.photos = [];
  C.lastBatch = [];
  C.prev = null;
  await queue.saveRun(C.run);
  renderCapture();
  showC("capture");
}

async function finish(): Promise<void> {
  if (C.run) await queue.clear(C.run.map);
  C.run = null;
  C.photos = [];
  $("c-resume").hidden = false;
  $("c-resume").textContent = "Thank you: your photos are in the map, and nothing of them is left on this phone.";
  await intro();
}

// --- wiring ----------------------------------------------------------------------------

let wired = false;

function wire(): void {
  if (wired) return;
  wired = true;
  $("c-start").addEventListener("click", () => void begin());
  $("c-map").addEventListener("change", () => void suggestMode());
  const input = $("c-photos") as HTMLInputElement;
  input.addEventListener("change", () => {
    const files = [...(input.files ?? [])];
    input.value = ""; // the same photos again still fire "change"
    if (files.length) void addFiles(files);
  });
  $("c-next").addEventListener("click", () => void setPhase((C.run?.phase ?? 0) + 1));
  $("c-prev").addEventListener("click", () => void setPhase((C.run?.phase ?? 0) - 1));
  $("c-drop").addEventListener("click", () => void dropFlagged());
  $("c-upload").addEventListener("click", async () => {
    const run = C.run;
    if (!run || C.photos.length === 0) return;
    run.state = "uploading";
    await queue.saveRun(run);
    showC("upload");
    renderUpload();
    void uploadLoop();
  });
  $("u-retry").addEventListener("click", () => C.wake?.());
  $("f-more").addEventListener("click", () => void more());
  $("f-done").addEventListener("click", () => void finish());
}
