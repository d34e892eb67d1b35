// A folder served on 127.0.0.1 (a free port), as a web server serves a tileset to a client; shared by the
// test clients (clients.mjs, tileset_lod.mjs). Paths outside the folder and missing files answer 404.
import path from 'node:path';
import http from 'node:http';
import { readFile } from 'node:fs/promises';

export async function serve(folder) {
  const server = http.createServer(async (req, res) => {
    try {
      const file = path.join(folder, decodeURIComponent(new URL(req.url, 'http://x').pathname));
      if (!file.startsWith(folder)) throw new Error('outside');
      res.end(await readFile(file));
    } catch {
      res.statusCode = 404;
      res.end();
    }
  });
  await new Promise((ok) => server.listen(0, '127.0.0.1', ok));
  return server;
}
