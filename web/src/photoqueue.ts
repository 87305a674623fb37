// The contributor's photos, queued on the phone (IndexedDB) until the server has them, so
// that neither a lost connection nor a reload (nor the phone killing the tab) loses one.
//
// Used only in contributor mode: the locate-and-route pages keep nothing (docs/mobile.md).
// One run per map: its settings, the upload session it sends to, and its photos, each
// with its blob until the session's commit is acknowledged (then only the name, the
// phase, the hints and a small thumbnail stay, for the feedback). "Finish" deletes it all.

export type Mode = "build" | "grow";
export type RunState = "capturing" | "uploading" | "committed";

export interface Run {
  map: string;
  mode: Mode;
  prefix: string; // photo names are `${prefix}-${seq}`: unique in the map, in capture order
  seq: number; // the last sequence number given
  phase: number; // 0: loop one way, 1: back the other way, 2: the aisles
  state: RunState;
  createdAt: number;
  uploadId: string | null;
  partBytes: number;
  jobId: string | null;
  gcp: string | null;
}

export type PhotoState = "queued" | "stored" | "refused";

export interface QueuedPhoto {
  name: string;
  map: string;
  seq: number;
  phase: number;
  original: string; // the file's name on the phone
  type: string;
  size: number;
  blob: Blob | null; // null once the commit is acknowledged
  thumb: string; // a small JPEG data URL (the strip, the feedback)
  hints: string[];
  measures: Record<string, number | null>; // photocheck.ts's: brightness, sharpness, ...
  state: PhotoState;
  reason: string | null;
}

const DB = "indoornav-contribute";

function req<T>(r: IDBRequest<T>): Promise<T> {
  return new Promise((ok, fail) => {
    r.onsuccess = () => ok(r.result);
    r.onerror = () => fail(r.error);
  });
}

function done(tx: IDBTransaction): Promise<void> {
  return new Promise((ok, fail) => {
    tx.oncomplete = () => ok();
    tx.onerror = () => fail(tx.error);
    tx.onabort = () => fail(tx.error ?? new Error("aborted"));
  });
}

let opened: Promise<IDBDatabase> | null = null;

function db(): Promise<IDBDatabase> {
  if (!opened) {
    opened = new Promise((ok, fail) => {
      const r = indexedDB.open(DB, 1);
      r.onupgradeneeded = () => {
        const d = r.result;
        d.createObjectStore("runs", { keyPath: "map" });
        d.createObjectStore("photos", { keyPath: "name" }).createIndex("map", "map");
      };
      r.onsuccess = () => ok(r.result);
      r.onerror = () => fail(r.error);
    });
  }
  return opened;
}

export const queue = {
  async run(map: string): Promise<Run | null> {
    const tx = (await db()).transaction("runs");
    return ((await req(tx.objectStore("runs").get(map))) as Run | undefined) ?? null;
  },

  async saveRun(run: Run): Promise<void> {
    const tx = (await db()).transaction("runs", "readwrite");
    tx.objectStore("runs").put(run);
    await done(tx);
  },

  /** Photos of a map in name order (= capture order). */
  async photos(map: string): Promise<QueuedPhoto[]> {
    const tx = (await db()).transaction("photos");
    const all = (await req(tx.objectStore("photos").index("map").getAll(map))) as QueuedPhoto[];
    return all.sort((a, b) => (a.name < b.name ? -1 : a.name > b.name ? 1 : 0));
  },

  /** A new photo and the run's new sequence number, in one transaction. */
  async add(run: Run, photo: QueuedPhoto): Promise<void> {
    const tx = (await db()).transaction(["runs", "photos"], "readwrite");
    tx.objectStore("photos").put(photo);
    tx.objectStore("runs").put(run);
    await done(tx);
  },

  async put(photo: QueuedPhoto): Promise<void> {
    const tx = (await db()).transaction("photos", "readwrite");
    tx.objectStore("photos").put(photo);
    await done(tx);
  },

  async remove(names: string[]): Promise<void> {
    const tx = (await db()).transaction("photos", "readwrite");
    for (const n of names) tx.objectStore("photos").delete(n);
    await done(tx);
  },

  /** The run and all its photos: nothing of it stays on the phone. */
  async clear(map: string): Promise<void> {
    const names = (await queue.photos(map)).map((p) => p.name);
    const tx = (await db()).transaction(["runs", "photos"], "readwrite");
    for (const n of names) tx.objectStore("photos").delete(n);
    tx.objectStore("runs").delete(map);
    await done(tx);
  },
};
