// A 3D Tiles client's view-dependent selection, with loaders.gl as the reader (tests/test_tiles3d.py runs it).
//
//   node tileset_lod.mjs DIR/tileset.json MAX_SSE HEIGHT_M [HEIGHT_M ...]
//
// For a camera HEIGHT_M above the middle of the root's box (tile frame, z up), looking down with a 60°
// vertical field of view on a 1080-pixel-high screen, select tiles as CesiumJS does: a tile's screen-space
// error is geometricError · 1080 / (2 · distance · tan 30°), with distance from the camera to the tile's
// box; a tile whose error exceeds MAX_SSE (CesiumJS's maximumScreenSpaceError, default 16) is refined
// (refine ADD: its content and its children's; REPLACE: its children's instead of its own). Every selected
// tile's GLB is loaded and decoded by loaders.gl and its POINTS counted.
//
// Prints one JSON object per height: {height_m, tiles, points, contents_loaded}; the last line is
// {total_tiles, total_points} over the whole tree (every content loaded), for comparison.
import path from 'node:path';
import { load } from '@loaders.gl/core';
import { Tiles3DLoader } from '@loaders.gl/3d-tiles';
import { serve } from './serve.mjs';

const SCREEN_H = 1080;
const FOV_Y = Math.PI / 3;

// Distance from a point to an axis-aligned box given as 3D Tiles' centre + three half-axis vectors.
function boxDistance(box, p) {
  let s = 0;
  for (let a = 0; a < 3; a++) {
    const h = Math.abs(box[3 + 3 * a + a]);
    const d = Math.max(0, Math.abs(p[a] - box[a]) - h);
    s += d * d;
  }
  return Math.sqrt(s);
}

function sse(tile, camera) {
  const d = boxDistance(tile.boundingVolume.box, camera);
  if (d === 0) return Infinity;
  return (tile.geometricError * SCREEN_H) / (2 * d * Math.tan(FOV_Y / 2));
}

function select(tile, camera, maxSse, refine, out) {
  const mode = tile.refine ?? refine;  // loaders.gl turns 'ADD' / 'REPLACE' into TILE_REFINEMENT 1 / 2
  const kids = tile.children || [];
  const deeper = kids.length > 0 && sse(tile, camera) > maxSse;
  if (!deeper || mode === 'ADD' || mode === 1) {
    if (tile.content?.uri || tile.contentUrl) out.push(tile);
  }
  if (deeper) for (const k of kids) select(k, camera, maxSse, mode, out);
}

function all(tile, out) {
  if (tile.content?.uri || tile.contentUrl) out.push(tile);
  for (const k of tile.children || []) all(k, out);
}

async function main() {
  const [file, maxSseArg, ...heights] = process.argv.slice(2);
  if (!file || heights.length === 0) {
    console.error('usage: node tileset_lod.mjs TILESET.json MAX_SSE HEIGHT_M [HEIGHT_M ...]');
    process.exit(2);
  }
  const folder = path.dirname(path.resolve(file));
  const server = await serve(folder);
  const base = `http://127.0.0.1:${server.address().port}`;
  try {
    const json = await load(`${base}/${path.basename(file)}`, Tiles3DLoader, { '3d-tiles': { isTileset: true } });
    const counts = new Map();
    async function points(tile) {
      const uri = tile.content?.uri || tile.contentUrl;
      if (!counts.has(uri)) {
        const url = /^https?:/.test(uri) ? uri : `${base}/${uri}`;
        const content = await load(url, Tiles3DLoader, { '3d-tiles': { isTileset: false, loadGLTF: true } });
        let n = 0;
        for (const mesh of content.gltf.meshes || []) {
          for (const prim of mesh.primitives) if ((prim.mode ?? 4) === 0) n += prim.attributes.POSITION.count;
        }
        counts.set(uri, n);
      }
      return counts.get(uri);
    }
    const box = json.root.boundingVolume.box;
    for (const h of heights.map(Number)) {
      const camera = [box[0], box[1], box[2] + h];
      const chosen = [];
      select(json.root, camera, Number(maxSseArg), json.root.refine ?? 'ADD', chosen);
      let n = 0;
      for (const t of chosen) n += await points(t);
      console.log(JSON.stringify({ height_m: h, tiles: chosen.length, points: n, contents_loaded: counts.size }));
    }
    const every = [];
    all(json.root, every);
    let total = 0;
    for (const t of every) total += await points(t);
    console.log(JSON.stringify({ total_tiles: every.length, total_points: total }));
  } finally {
    server.close();
  }
}

await main();
