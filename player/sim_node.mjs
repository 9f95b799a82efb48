// Simulate an experience_live.glb in node with Rapier (the player's live mode, without rendering).
// Usage: node player/sim_node.mjs experience_live.glb [--out result.json] [--rate 60] [--seconds S] [--iterations N]
// Writes the bodies' poses and the room's translation (glTF world axes) at --rate Hz and the physics step times
// (ms, one core).
import fs from 'node:fs';
import RAPIER from '@dimforge/rapier3d-compat';
import { parseGlb } from './glb.js';
import { animationDuration, createLiveWorld, STEP_S } from './live_physics.js';

function arg(name, fallback) {
  const i = process.argv.indexOf(name);
  return i > 0 ? process.argv[i + 1] : fallback;
}

const file = process.argv[2];
if (!file || file.startsWith('--')) {
  console.error('usage: node sim_node.mjs experience_live.glb [--out result.json] [--rate 60] [--seconds S]');
  process.exit(2);
}
let gltf;
try {
  const data = fs.readFileSync(file);
  gltf = parseGlb(data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength));
} catch (err) {
  console.error(`${file}: ${err.message}`);
  process.exit(1);
}
await RAPIER.init();
const sim = createLiveWorld(RAPIER, gltf, { solverIterations: Number(arg('--iterations', 8)) });
if (!sim.room) {
  console.error(`${file}: no kinematic room body (is it experience_live.glb?)`);
  process.exit(1);
}
const seconds = Number(arg('--seconds', animationDuration(gltf)));
const every = Math.max(1, Math.round(1 / (Number(arg('--rate', 60)) * STEP_S)));
const out = { file, step_s: STEP_S, sample_every_steps: every, names: sim.bodies.map((b) => b.name),
              ids: sim.bodies.map((b) => gltf.json.nodes[b.node].extras?.quake_id ?? b.name), times: [],
              translations: [], rotations: [], room_translations: [], step_ms: [] };
const record = () => {
  const poses = sim.poses();
  out.times.push(sim.time);
  out.translations.push(poses.map((p) => p.translation));
  out.rotations.push(poses.map((p) => p.rotation));
  const r = sim.room.translation();
  out.room_translations.push([r.x, r.y, r.z]);
};
record();
const n = Math.round(seconds / STEP_S);
for (let k = 0; k < n; k++) {
  const t0 = process.hrtime.bigint();
  sim.step();
  out.step_ms.push(Number(process.hrtime.bigint() - t0) / 1e6);
  if (sim.steps % every === 0) record();
}
const sorted = [...out.step_ms].sort((a, b) => a - b);
const pick = (q) => sorted[Math.min(sorted.length - 1, Math.floor(q * sorted.length))];
out.step_stats_ms = { steps: sorted.length, mean: sorted.reduce((a, b) => a + b, 0) / sorted.length,
                      p50: pick(0.5), p95: pick(0.95), p99: pick(0.99), max: sorted[sorted.length - 1] };
delete out.step_ms;
const text = JSON.stringify(out);
const dest = arg('--out', null);
if (dest) {
  const tmp = `${dest}.tmp${process.pid}`;
  fs.writeFileSync(tmp, text);
  fs.renameSync(tmp, dest);
} else {
  process.stdout.write(text + '\n');
}
console.error(`simulated ${seconds.toFixed(2)} s of ${sim.bodies.length} bodies in ${sorted.length} steps: ` +
              `step mean ${out.step_stats_ms.mean.toFixed(3)} ms, p95 ${out.step_stats_ms.p95.toFixed(3)} ms`);
