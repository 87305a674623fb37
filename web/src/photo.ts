// A localisation photo made small before it is sent: a phone's 12-48 MP original is several
// MB, and the localiser describes it at 1280 px anyway. The copy is upright (the browser
// applies the EXIF orientation when it decodes), at most QUERY_MAX_SIDE px on its long
// side, JPEG; a canvas drops the EXIF, so the original's 35 mm equivalent focal length goes
// beside it as the `focal_35mm` form field (it does not change when a photo is scaled).
// The same rule is reproduced in tests/test_phone_photos.py.

export const QUERY_MAX_SIDE = 1600;
export const QUERY_JPEG_QUALITY = 0.9;
// A photo within the size limit is sent as taken (EXIF and all) unless it is this heavy.
const KEEP_ORIGINAL_BYTES = 1_500_000;

export interface QueryPhoto {
  blob: Blob;
  name: string;
  focal35mm: number | null; // the original's EXIF FocalLengthIn35mmFilm, when it has one
  resized: boolean;
}

/** Long side at most `max`, aspect kept, each side rounded: the size of the copy. */
export function fitWithin(width: number, height: number, max: number = QUERY_MAX_SIDE): [number, number] {
  const s = Math.min(1, max / Math.max(width, height));
  return [Math.max(1, Math.round(width * s)), Math.max(1, Math.round(height * s))];
}

/** The EXIF FocalLengthIn35mmFilm (0xA405) of a JPEG, or null. Reads the first 128 KB only. */
export async function exifFocal35mm(file: Blob): Promise<number | null> {
  const buf = new DataView(await file.slice(0, 131072).arrayBuffer());
  if (buf.byteLength < 4 || buf.getUint16(0) !== 0xffd8) return null;
  let i = 2;
  while (i + 4 <= buf.byteLength && buf.getUint8(i) === 0xff) {
    const marker = buf.getUint8(i + 1);
    const len = buf.getUint16(i + 2);
    if (marker === 0xda) break; // start of scan: no EXIF before the pixels
    if (marker === 0xe1 && i + 10 <= buf.byteLength && buf.getUint32(i + 4) === 0x45786966) {
      return tiffFocal35mm(buf, i + 10, Math.min(buf.byteLength, i + 2 + len)); // "Exif\0\0"
    }
    i += 2 + len;
  }
  return null;
}

function tiffFocal35mm(v: DataView, tiff: number, end: number): number | null {
  try {
    const le = v.getUint16(tiff) === 0x4949; // "II": little-endian
    const u16 = (o: number) => v.getUint16(tiff + o, le);
    const u32 = (o: number) => v.getUint32(tiff + o, le);
    const entry = (ifd: number, tag: number): number | null => {
      const n = u16(ifd);
      for (let k = 0; k < n; k++) {
        const e = ifd + 2 + 12 * k;
        if (tiff + e + 12 > end) return null;
        if (u16(e) === tag) return e;
      }
      return null;
    };
    const ifd0 = u32(4);
    const ptr = entry(ifd0, 0x8769); // the Exif sub-IFD
    if (ptr === null) return null;
    const e = entry(u32(ptr + 8), 0xa405);
    if (e === null) return null;
    const type = u16(e + 2);
    const f = type === 3 ? u16(e + 8) : type === 4 ? u32(e + 8) : 0; // SHORT (or LONG)
    return f > 0 ? f : null;
  } catch {
    return null; // a truncated or odd EXIF block: no focal length, the photo still goes
  }
}

async function decode(file: Blob): Promise<HTMLImageElement> {
  const url = URL.createObjectURL(file);
  try {
    const img = new Image();
    img.src = url;
    await img.decode(); // browsers apply the EXIF orientation (CSS image-orientation: from-image)
    return img;
  } finally {
    URL.revokeObjectURL(url);
  }
}

function canvas(w: number, h: number): [HTMLCanvasElement, CanvasRenderingContext2D] {
  const c = document.createElement("canvas");
  c.width = w;
  c.height = h;
  const ctx = c.getContext("2d");
  if (!ctx) throw new Error("no 2D canvas");
  ctx.imageSmoothingEnabled = true;
  ctx.imageSmoothingQuality = "high";
  return [c, ctx];
}

/** The photo to send for localisation (see the top of this file). Never fails: a photo the
 * browser cannot decode (HEIC on some browsers) or shrink goes as taken. */
export async function queryPhoto(file: File): Promise<QueryPhoto> {
  const name = file.name || "photo.jpg";
  const asTaken: QueryPhoto = { blob: file, name, focal35mm: null, resized: false };
  let img: HTMLImageElement;
  try {
    img = await decode(file);
  } catch {
    return asTaken;
  }
  const w = img.naturalWidth;
  const h = img.naturalHeight;
  if (!w || !h || (Math.max(w, h) <= QUERY_MAX_SIDE && file.size <= KEEP_ORIGINAL_BYTES)) return asTaken;
  const [tw, th] = fitWithin(w, h);
  try {
    // Halving steps, then the last one: each draw averages about 2x2 pixels, so the copy
    // does not alias the way one large step can on some browsers.
    let src: CanvasImageSource = img;
    let sw = w;
    let sh = h;
    while (sw >= 2 * tw && sh >= 2 * th) {
      const [c, ctx] = canvas(Math.round(sw / 2), Math.round(sh / 2));
      ctx.drawImage(src, 0, 0, c.width, c.height);
      src = c;
      sw = c.width;
      sh = c.height;
    }
    const [c, ctx] = canvas(tw, th);
    ctx.drawImage(src, 0, 0, tw, th);
    const blob = await new Promise<Blob | null>((ok) => c.toBlob(ok, "image/jpeg", QUERY_JPEG_QUALITY));
    if (!blob || blob.size >= file.size) return asTaken;
    const focal35mm = await exifFocal35mm(file);
    return { blob, name: name.replace(/\.[^.]*$/, "") + ".jpg", focal35mm, resized: true };
  } catch {
    return asTaken;
  }
}
