// The app shell for installing and opening the page offline. Only the client's own files
// are cached; API answers (positions, photos, routes) never are. The cache name changes with
// every build (build.mjs fills it in), so an update replaces the old shell.
const CACHE = "indoornav-shell-__BUILD__";
const SHELL = ["./", "app.js", "app.css", "manifest.webmanifest", "icon.svg", "icon-192.png", "icon-512.png"];

self.addEventListener("install", (e) => {
  e.waitUntil(caches.open(CACHE).then((c) => c.addAll(SHELL)).then(() => self.skipWaiting()));
});

self.addEventListener("activate", (e) => {
  e.waitUntil(
    caches.keys()
      .then((keys) => Promise.all(keys.filter((k) => k !== CACHE).map((k) => caches.delete(k))))
      .then(() => self.clients.claim()),
  );
});

self.addEventListener("fetch", (e) => {
  const url = new URL(e.request.url);
  const scope = new URL(self.registration.scope);
  // Only GETs of the shell itself; everything else (the API) goes to the network untouched.
  if (e.request.method !== "GET" || url.origin !== scope.origin || !url.pathname.startsWith(scope.pathname)) return;
  // Network first, so a fresh build is used as soon as it is reachable; the cache when offline.
  e.respondWith(
    fetch(e.request)
      .then((r) => {
        if (r.ok) {
          const copy = r.clone();
          const key = url.pathname === scope.pathname ? "./" : e.request;
          caches.open(CACHE).then((c) => c.put(key, copy));
        }
        return r;
      })
      .catch(() => caches.match(url.pathname === scope.pathname ? "./" : e.request).then((r) => r || Response.error())),
  );
});
