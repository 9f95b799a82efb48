// Load experience.glb and experience_live.glb with three.js's GLTFLoader in node and check what engines read:
// lights (KHR_lights_punctual), animation tracks, OMI physics bodies and shapes, the audio emitter, names.
// Usage: node player/check_gltf_node.mjs EXPERIENCE_DIR   (prints a JSON report; exit 1 when a check fails)
import fs from 'node:fs';
import path from 'node:path';
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

// node has no DOM: images decode to 1x1 stand-ins (the checks are about structure, not pixels)
globalThis.self = globalThis;
globalThis.document = {
  createElementNS: () => {
    const img = { listeners: {}, width: 1, height: 1,
      addEventListener(type, fn) { this.listeners[type] = fn; },
      removeEventListener() {},
      set src(v) { this._src = v; setTimeout(() => this.listeners.load && this.listeners.load.call(this), 0); },
      get src() { return this._src; } };
    return img;
  },
};

const dir = process.argv[2];
if (!dir) { console.error('usage: node check_gltf_node.mjs EXPERIENCE_DIR'); process.exit(2); }
const failures = [];
const check = (ok, message) => { if (!ok) failures.push(message); };

async function load(file) {
  const data = fs.readFileSync(path.join(dir, file));
  const buf = data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength);
  return new GLTFLoader().parseAsync(buf, '');
}

const report = {};
for (const [file, variant] of [['experience.glb', 'baked'], ['experience_live.glb', 'live']]) {
  const gltf = await load(file);
  const json = gltf.parser.json;
  const lights = [], bodies = {}, names = [];
  let roomType = null;
  gltf.scene.traverse((o) => {
    if (o.isLight) lights.push({ type: o.type, intensity: o.intensity });
    names.push(o.name);
    const ext = gltf.parser.associations.get(o);
    const node = ext && ext.nodes !== undefined ? json.nodes[ext.nodes] : null;
    const motion = node?.extensions?.OMI_physics_body?.motion;
    if (motion) bodies[motion.type] = (bodies[motion.type] || 0) + 1;
    if (motion && node.extras?.quake_room) roomType = motion.type;
  });
  const clip = gltf.animations[0];
  const tracks = clip ? clip.tracks.map((t) => t.name) : [];
  const shapes = json.extensions?.OMI_physics_shape?.shapes || [];
  const audio = json.extensions?.KHR_audio_emitter;
  // every animated node must be found by its (sanitised) name: three.js binds tracks by name
  const unbound = tracks.filter((t) => !gltf.scene.getObjectByName(t.split('.')[0]));
  const r = { lights: lights.length, spot: lights.filter((l) => l.type === 'SpotLight').length,
              point: lights.filter((l) => l.type === 'PointLight').length, tracks: tracks.length,
              duration_s: clip ? clip.duration : 0, bodies, shapes: shapes.length,
              audio_uri: audio?.audio?.[0]?.uri || null, cameras: gltf.cameras.length, unbound,
              dotted_names: names.filter((n) => n.includes('.')).length, room: roomType };
  report[variant] = r;
  check(r.lights > 0 && lights.every((l) => l.intensity > 0), `${file}: no lit lights`);
  check(r.tracks > 0 && unbound.length === 0, `${file}: animation tracks ${r.tracks}, unbound ${unbound}`);
  check(r.shapes > 0, `${file}: no OMI_physics_shape`);
  check(r.audio_uri && fs.existsSync(path.join(dir, r.audio_uri)), `${file}: audio emitter uri missing`);
  check(r.cameras === 1, `${file}: ${r.cameras} cameras`);
  check(r.dotted_names === 0, `${file}: names with dots`);
  if (variant === 'baked') {
    check(!bodies.dynamic && bodies.kinematic > 0 && roomType === 'static', `${file}: bodies ${JSON.stringify(bodies)}, room ${roomType}`);
  } else {
    check(bodies.dynamic > 0 && !bodies.static && roomType === 'kinematic', `${file}: bodies ${JSON.stringify(bodies)}, room ${roomType}`);
    check(tracks.includes('Room.position'), `${file}: no room track`);
  }
}
report.failures = failures;
process.stdout.write(JSON.stringify(report) + '\n');
process.exit(failures.length ? 1 : 0);
