// Builds the client into web/dist, the folder the gateway serves at /app/:
// src/main.ts bundled and minified by esbuild, public/ copied beside it.
// The service worker's cache name carries a hash of the build, so a new build
// replaces the old app shell on the phone instead of serving it stale.
import { createHash } from "node:crypto";
import { cpSync, mkdirSync, readFileSync, rmSync, writeFileSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";
import * as esbuild from "esbuild";

const here = dirname(fileURLToPath(import.meta.url));
const dist = join(here, "dist");
rmSync(dist, { recursive: true, force: true });
mkdirSync(dist, { recursive: true });

await esbuild.build({
  entryPoints: [join(here, "src", "main.ts")],
  outfile: join(dist, "app.js"),
  bundle: true,
  minify: true,
  sourcemap: true,
  format: "esm",
  // Phones of the last few years: Chrome, Safari and Firefox all run ES2020.
  target: "es2020",
  logLevel: "warning",
});
cpSync(join(here, "public"), dist, { recursive: true });

const hash = createHash("sha256");
for (const f of ["app.js", "index.html", "app.css", "manifest.webmanifest"]) {
  hash.update(readFileSync(join(dist, f)));
}
const sw = join(dist, "sw.js");
writeFileSync(sw, readFileSync(sw, "utf8").replace("__BUILD__", hash.digest("hex").slice(0, 12)));
console.log(`web: built ${dist}`);
