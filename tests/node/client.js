// Calls matmap from Node (@grpc/grpc-js + @grpc/proto-loader) using only protos/matmap/v1:
// GetModelInfo, Segment, and a small mapping session (create, integrate, the per-frame
// IntegrateStream with one bad frame, GetSession bounds, query, close).
// Usage: node client.js HOST:PORT PROTO_ROOT ; prints one JSON object with what it saw.
'use strict';
const path = require('path');
const crypto = require('crypto');
const grpc = require('@grpc/grpc-js');
const protoLoader = require('@grpc/proto-loader');

const [target, protoRoot] = process.argv.slice(2);
const definition = protoLoader.loadSync(
  ['matmap/v1/segmentation.proto', 'matmap/v1/mapping.proto'].map((p) => path.join(protoRoot, p)),
  { includeDirs: [protoRoot], keepCase: true, longs: Number, enums: String, defaults: true, oneofs: true });
const v1 = grpc.loadPackageDefinition(definition).matmap.v1;
const options = { 'grpc.max_receive_message_length': 64 << 20, 'grpc.max_send_message_length': 64 << 20 };
const credentials = grpc.credentials.createInsecure();
const segmentation = new v1.Segmentation(target, credentials, options);
const mapping = new v1.Mapping(target, credentials, options);

function call(client, method, request, metadata) {
  return new Promise((resolve, reject) => {
    const deadline = new Date(Date.now() + 20000);
    client[method](request, metadata || new grpc.Metadata(), { deadline }, (err, response) =>
      (err ? reject(err) : resolve(response)));
  });
}

function solidRgb(width, height, [r, g, b]) {
  const data = Buffer.alloc(width * height * 3);
  for (let i = 0; i < width * height; i += 1) { data[3 * i] = r; data[3 * i + 1] = g; data[3 * i + 2] = b; }
  return { width, height, encoding: 'ENCODING_RGB8', data };
}

async function main() {
  const out = {};
  const info = await call(segmentation, 'GetModelInfo', {});
  out.classes = info.classes;
  out.crf_iterations = info.crf_iterations;
  const brick = info.palette[0];
  const width = 80; const height = 60;
  const seg = await call(segmentation, 'Segment', { image: solidRgb(width, height, [brick.r, brick.g, brick.b]), sequence: 5 });
  out.segment = { width: seg.labels.width, height: seg.labels.height, encoding: seg.labels.encoding,
                  labels: Array.from(new Set(seg.labels.data)), sequence: seg.sequence };

  // Mapping session: a brick wall 1 m in front of the camera.
  const sessionId = crypto.randomBytes(16).toString('hex');
  const md = new grpc.Metadata();
  md.set('x-matmap-session', sessionId);
  const created = await call(mapping, 'CreateSession', { session_id: sessionId, config: {
    intrinsics: { width, height, fx: 70, fy: 70, cx: 39.5, cy: 29.5 }, voxel_size_m: 0.05 } }, md);
  out.created = created.session_id === sessionId;
  const depth = Buffer.alloc(width * height * 2);
  for (let i = 0; i < width * height; i += 1) depth.writeUInt16LE(1000, 2 * i);
  const identity = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];
  const frame = await call(mapping, 'IntegrateFrame', { session_id: sessionId, camera_to_world: { matrix: identity },
    frame: { color: solidRgb(width, height, [brick.r, brick.g, brick.b]),
             depth: { width, height, encoding: 'ENCODING_DEPTH_16UC1', data: depth, depth_scale: 1000 } } }, md);
  out.integrated = frame.integrated;
  out.points = frame.points_integrated;
  // IntegrateStream: three frames, the middle one with a bad depth_scale; every frame is answered.
  const stream = mapping.IntegrateStream(md);
  const answers = [];
  const streamDone = new Promise((resolve, reject) => {
    stream.on('data', (a) => answers.push(a));
    stream.on('end', resolve);
    stream.on('error', reject);
  });
  for (let i = 0; i < 3; i += 1) {
    const pose = identity.slice(); pose[3] = 0.05 * i;
    stream.write({ frame: { session_id: sessionId, camera_to_world: { matrix: pose, frame_id: 'map' },
      frame: { sequence: i + 1, frame_id: 'camera_optical', color: solidRgb(width, height, [brick.r, brick.g, brick.b]),
               depth: { width, height, encoding: 'ENCODING_DEPTH_16UC1', data: depth, depth_scale: i === 1 ? -1 : 1000 } } } });
  }
  stream.end();
  await streamDone;
  out.stream = answers.map((a) => (a.outcome === 'result'
    ? { index: a.index, integrated: a.result.integrated, frame_id: a.result.frame_id, model: a.model.id !== '' }
    : { index: a.index, error: a.error.code_name, reason: a.error.reason,
        fields: a.error.field_violations.map((v) => v.field) }));
  const got = await call(mapping, 'GetSession', { session_id: sessionId }, md);
  const b = got.session.stats.bounds;
  out.bounds = got.session.stats.bounds ? [b.min.z, b.max.z] : null;
  const answer = await call(mapping, 'QueryRegion', { session_id: sessionId,
    box: { min: { x: -2, y: -2, z: 0.9 }, max: { x: 2, y: 2, z: 1.1 } } }, md);
  out.query = { voxel_count: answer.voxel_count, dominant: answer.dominant_class_name,
                confidence: answer.dominant_confidence };
  try {
    await call(mapping, 'QueryRegion', { session_id: 'not-hex' }, md);
    out.bad_request_code = 'OK';
  } catch (err) {
    out.bad_request_code = grpc.status[err.code];
  }
  await call(mapping, 'CloseSession', { session_id: sessionId }, md);
  out.closed = true;
  process.stdout.write(JSON.stringify(out) + '\n');
}

main().catch((err) => { process.stderr.write(`node client failed: ${err.stack || err}\n`); process.exit(1); });
