// A Foxglove WebSocket client made of Foxglove's own protocol library (@foxglove/ws-protocol), decoding each
// channel with the schema the server advertises (protobuf: protobufjs from the FileDescriptorSet; json).
// tests/test_foxglove.py and bench/foxglove.py run it.
//
//   node foxglove_client.mjs ws://127.0.0.1:8765 [--timeout-s 90] [--min-points 100000] [--drones a,b]
//                            [--min-triangles 1] [--stamps]
//
// Subscribes to every advertised channel. Stops when the map tiles hold --min-points points, SceneUpdates with
// --min-triangles triangles came and every --drones drone has a FrameTransform from `map` (or at --timeout-s).
// Prints one JSON object per line: {"channels": [...]} per advertisement, {"stamp": ...} per map tile message
// with --stamps, and the summary last: the newest message of each tile topic decoded, points counted and
// checked finite.
import wsProtocol from '@foxglove/ws-protocol';
import WebSocket from 'ws';
import protobuf from 'protobufjs';
import 'protobufjs/ext/descriptor/index.js';

const { FoxgloveClient } = wsProtocol;

const args = process.argv.slice(2);
const url = args[0];
const opt = (name, dflt) => {
  const i = args.indexOf(name);
  return i >= 0 ? args[i + 1] : dflt;
};
const timeoutS = Number(opt('--timeout-s', '90'));
const minPoints = Number(opt('--min-points', '100000'));
const drones = (opt('--drones', '') || '').split(',').filter((s) => s);
const minTriangles = Number(opt('--min-triangles', '1'));
const stamps = args.includes('--stamps');

const t0 = Date.now();
const channels = new Map(); // channel id -> {topic, schemaName, encoding, decode}
const bySub = new Map(); // subscription id -> channel id
const tiles = new Map(); // tile topic -> {points, finite, first: [x, y, z]}
const frames = new Map(); // child frame -> parent frame
let triangles = 0, sceneUpdates = 0, pointMessages = 0, decodeErrors = 0, firstError = '';
const counts = {};

const decoders = new Map(); // schema name + schema -> decode: one protobuf Root per schema, not per channel

function decoderFor(ch) {
  const key = `${ch.encoding} ${ch.schemaName} ${ch.schema}`;
  if (!decoders.has(key)) decoders.set(key, makeDecoder(ch));
  return decoders.get(key);
}

function makeDecoder(ch) {
  if (ch.encoding === 'protobuf') {
    const set = protobuf.descriptor.FileDescriptorSet.decode(Buffer.from(ch.schema, 'base64'));
    const type = protobuf.Root.fromDescriptor(set).lookupType(ch.schemaName);
    return (bytes) => type.toObject(type.decode(bytes), { longs: Number, bytes: Buffer, defaults: true });
  }
  if (ch.encoding === 'json') return (bytes) => JSON.parse(new TextDecoder().decode(bytes));
  return null;
}

const SIZES = { 1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8 };

// A foxglove.PointCloud's points, read from its packed data by its own field table.
function cloudPoints(msg) {
  const f = Object.fromEntries(msg.fields.map((x) => [x.name, x]));
  for (const n of ['x', 'y', 'z']) if (!f[n] || f[n].type !== 7) throw new Error(`PointCloud field ${n} is not float32`);
  const data = msg.data, stride = msg.pointStride;
  const view = new DataView(data.buffer, data.byteOffset, data.byteLength);
  const n = stride > 0 ? Math.floor(data.byteLength / stride) : 0;
  if (n * stride !== data.byteLength) throw new Error(`data ${data.byteLength} B is not a multiple of ${stride}`);
  let finite = true;
  let first = null;
  for (let i = 0; i < n; i++) {
    const o = i * stride;
    const x = view.getFloat32(o + f.x.offset, true), y = view.getFloat32(o + f.y.offset, true);
    const z = view.getFloat32(o + f.z.offset, true);
    if (!Number.isFinite(x) || !Number.isFinite(y) || !Number.isFinite(z)) finite = false;
    if (i === 0) first = [x, y, z];
  }
  for (const x of msg.fields) if (x.offset + SIZES[x.type] > stride) throw new Error(`field ${x.name} past stride`);
  return { points: n, finite, first, fields: msg.fields.map((x) => x.name) };
}

function mapPoints() {
  let n = 0;
  for (const t of tiles.values()) n += t.points;
  return n;
}

function done() {
  return mapPoints() >= minPoints && triangles >= minTriangles && drones.every((d) => frames.get(`drone/${d}`) === 'map');
}

function finish(client, why) {
  const summary = {
    why, elapsed_s: (Date.now() - t0) / 1000, points: mapPoints(), tiles: tiles.size, point_messages: pointMessages,
    all_finite: [...tiles.values()].every((t) => t.finite), fields: [...tiles.values()][0]?.fields ?? [],
    scene_updates: sceneUpdates, triangles, frames: Object.fromEntries(frames), messages: counts,
    decode_errors: decodeErrors, first_error: firstError,
  };
  console.log(JSON.stringify(summary));
  client.close();
  process.exit(0);
}

// foxglove-sdk's server speaks the protocol as 'foxglove.sdk.v1' (the same messages as ws-protocol's
// 'foxglove.websocket.v1'; the client library leaves the subprotocol to the socket since 0.7.5).
const SUBPROTOCOLS = ['foxglove.sdk.v1', FoxgloveClient.SUPPORTED_SUBPROTOCOL];
const client = new FoxgloveClient({ ws: new WebSocket(url, SUBPROTOCOLS) });
const timer = setTimeout(() => finish(client, 'timeout'), timeoutS * 1000);
client.on('error', (e) => { console.error(`client error: ${e?.message ?? e}`); });
client.on('close', () => { clearTimeout(timer); finish(client, 'closed'); });
client.on('advertise', (chs) => {
  for (const ch of chs) {
    if (channels.has(ch.id)) continue; // advertised again: already subscribed
    let decode = null;
    try {
      decode = decoderFor(ch);
    } catch (e) {
      decodeErrors++;
      firstError ||= `${ch.topic}: schema: ${e.message}`;
    }
    channels.set(ch.id, { topic: ch.topic, schemaName: ch.schemaName, encoding: ch.encoding, decode });
    bySub.set(client.subscribe(ch.id), ch.id);
  }
  console.log(JSON.stringify({ channels: chs.map((c) => ({ topic: c.topic, schemaName: c.schemaName,
    encoding: c.encoding, schemaEncoding: c.schemaEncoding })) }));
});
client.on('message', ({ subscriptionId, data }) => {
  const ch = channels.get(bySub.get(subscriptionId));
  if (!ch || !ch.decode) return;
  counts[ch.schemaName] = (counts[ch.schemaName] || 0) + 1;
  let msg;
  try {
    msg = ch.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    if (ch.schemaName === 'foxglove.PointCloud' && ch.topic.includes('/map/tiles/')) {
      const c = cloudPoints(msg);
      tiles.set(ch.topic, c);
      pointMessages++;
      if (stamps) {
        const ts = msg.timestamp.seconds + msg.timestamp.nanos * 1e-9;
        console.log(JSON.stringify({ stamp: ts, recv: Date.now() / 1000, topic: ch.topic, points: c.points }));
      }
    } else if (ch.schemaName === 'foxglove.SceneUpdate') {
      sceneUpdates++;
      for (const e of msg.entities) for (const tri of e.triangles) {
        triangles += tri.indices.length ? tri.indices.length / 3 : tri.points.length / 3;
      }
    } else if (ch.schemaName === 'foxglove.FrameTransforms') {
      for (const tf of msg.transforms) frames.set(tf.childFrameId, tf.parentFrameId);
    }
  } catch (e) {
    decodeErrors++;
    firstError ||= `${ch.topic}: ${e.message}`;
  }
  if (done()) finish(client, 'done');
});
