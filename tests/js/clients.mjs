// The ecosystem's own readers as test clients (tests/test_gltf_tiles.py runs them).
//
//   node clients.mjs validate A.glb [B.glb ...]   Khronos glTF-Validator: one JSON report per file
//   node clients.mjs tileset DIR/tileset.json     loaders.gl: the tileset and every tile's content
//   node clients.mjs tilesets A/tileset.json ...  the same for each, printing only each one's summary
//
// Each prints one JSON object per line; the last line of `tileset` is the summary.
import { readFile } from 'node:fs/promises';
import path from 'node:path';
import validator from 'gltf-validator';
import { load } from '@loaders.gl/core';
import { Tiles3DLoader } from '@loaders.gl/3d-tiles';
import { serve } from './serve.mjs';

async function validate(files) {
  for (const file of files) {
    const bytes = new Uint8Array(await readFile(file));
    const report = await validator.validateBytes(bytes, { uri: path.basename(file), maxIssues: 50 });
    const i = report.issues;
    console.log(JSON.stringify({
      file, errors: i.numErrors, warnings: i.numWarnings, infos: i.numInfos, hints: i.numHints,
      messages: i.messages.filter((m) => m.severity <= 1).slice(0, 10),
    }));
  }
}

// Column-major 4x4 times a point.
function apply(m, p) {
  return [0, 1, 2].map((r) => m[r] * p[0] + m[4 + r] * p[1] + m[8 + r] * p[2] + m[12 + r]);
}

// The positions of a parsed glTF in the tile's frame: node translation + POSITION, then glTF's y-up
// turned z-up as 3D Tiles requires ((x, y, z) -> (x, -z, y)).
function tilePositions(gltf) {
  const out = [];
  for (const node of gltf.nodes || []) {
    if (!node.mesh) continue;
    const t = node.translation || [0, 0, 0];
    for (const prim of node.mesh.primitives) {
      const a = prim.attributes.POSITION;
      const v = a.value;
      for (let k = 0; k < a.count; k++) {
        const x = v[3 * k] + t[0], y = v[3 * k + 1] + t[1], z = v[3 * k + 2] + t[2];
        out.push([x, -z, y]);
      }
    }
  }
  return out;
}

// Largest distance outside an oriented box (centre + 3 half-axis vectors), in metres; 0 = inside.
function outsideBox(box, p) {
  const c = box.slice(0, 3);
  const d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
  let worst = 0;
  for (let a = 0; a < 3; a++) {
    const h = box.slice(3 + 3 * a, 6 + 3 * a);
    const len = Math.hypot(...h);
    const proj = (d[0] * h[0] + d[1] * h[1] + d[2] * h[2]) / len;
    worst = Math.max(worst, Math.abs(proj) - len);
  }
  return worst;
}

async function tileset(file, quiet = false) {
  const folder = path.dirname(path.resolve(file));
  const server = await serve(folder);
  try {
    await readTileset(`http://127.0.0.1:${server.address().port}/${path.basename(file)}`, quiet, file);
  } finally {
    server.close();
  }
}

async function readTileset(url, quiet = false, file = url) {
  const base = url.slice(0, url.lastIndexOf('/'));
  const json = await load(url, Tiles3DLoader, { '3d-tiles': { isTileset: true } });
  const summary = { file, version: json.asset?.version, tiles: 0, contents: 0, parsed: 0, points: 0, triangles: 0,
    worst_outside_m: 0, transform: json.root.transform || null, gltfUpAxis: json.asset?.gltfUpAxis || 'Y',
    errors: [] };
  const stack = [[json.root, null]];
  while (stack.length) {
    const [tile, parentError] = stack.pop();
    summary.tiles += 1;
    if (parentError !== null && tile.geometricError > parentError) {
      summary.errors.push(`${tile.contentUrl || 'tile'}: geometricError ${tile.geometricError} > parent's ${parentError}`);
    }
    for (const child of tile.children || []) stack.push([child, tile.geometricError]);
    const uri = tile.content?.uri || tile.contentUrl;
    if (!uri) continue;
    summary.contents += 1;
    const contentPath = /^https?:/.test(uri) ? uri : `${base}/${uri}`;
    try {
      const content = await load(contentPath, Tiles3DLoader, { '3d-tiles': { isTileset: false, loadGLTF: true } });
      const gltf = content.gltf;
      const pos = tilePositions(gltf);
      let outside = 0;
      for (const p of pos) outside = Math.max(outside, outsideBox(tile.boundingVolume.box, p));
      const prim = gltf.meshes[0].primitives[0];
      const mode = prim.mode ?? 4;
      const record = { uri, type: content.type, mode, vertices: pos.length, outside_m: outside,
        geometricError: tile.geometricError, extras: gltf.asset?.extras || {} };
      if (mode === 0) summary.points += pos.length;
      else summary.triangles += (prim.indices?.count || 0) / 3;
      summary.worst_outside_m = Math.max(summary.worst_outside_m, outside);
      summary.parsed += 1;
      if (!quiet) console.log(JSON.stringify(record));
    } catch (e) {
      summary.errors.push(`${uri}: ${e.message}`);
    }
  }
  console.log(JSON.stringify(summary));
}

const [cmd, ...args] = process.argv.slice(2);
if (cmd === 'validate') await validate(args);
else if (cmd === 'tileset') await tileset(args[0]);
else if (cmd === 'tilesets') for (const f of args) await tileset(f, true);
else {
  console.error('usage: node clients.mjs validate FILE... | tileset TILESET.json | tilesets TILESET.json...');
  process.exit(2);
}
