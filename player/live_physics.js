// Live mode: the experience's room simulated with Rapier from the glTF's OMI physics extensions.
//
// Reads experience_live.glb as the exporter writes it (quake_addon/gltf/experience.py):
//  * furniture: top-level nodes with OMI_physics_body.motion.type "dynamic" and `mass`; the node origin is the
//    centre of mass; its collider parts are child nodes with OMI_physics_body.collider.shape (box or convex);
//  * the room: one node with motion.type "kinematic" whose translation channel is the ground displacement, and
//    fixed furniture: kinematic nodes moved by their own translation channels (rest + the same displacement);
//  * extras quake_friction / quake_restitution: material values.  A contact's friction is the geometric mean of
//    its two bodies' values (docs/scene_model.md): each collider gets sqrt(mu) with Rapier's Multiply rule, so a
//    pair gets sqrt(mu_a * mu_b) exactly; restitution is the product (Bullet's rule), Multiply again.
// The body's mass is shared among its parts by volume (uniform density), so Rapier's centre of mass is the
// volume-weighted centroid of the parts, which is where the exporter put the node origin; the inertia is
// Rapier's exact one for the parts (Bullet's is that of the compound's bounding box).
// Fixed step (default 1/120 s); the same file runs in the browser and in node (sim_node.mjs).
import { readAccessor, sampleVec3 } from './glb.js';

export const STEP_S = 1 / 120;
export const GRAVITY = 9.81;

function shapeDesc(RAPIER, gltf, shapeIndex) {
  const shape = gltf.json.extensions.OMI_physics_shape.shapes[shapeIndex];
  if (shape.type === 'box') {
    const [sx, sy, sz] = shape.box.size;
    return RAPIER.ColliderDesc.cuboid(sx / 2, sy / 2, sz / 2);
  }
  if (shape.type === 'convex') {
    const mesh = gltf.json.meshes[shape.convex.mesh];
    const points = readAccessor(gltf, mesh.primitives[0].attributes.POSITION);
    const desc = RAPIER.ColliderDesc.convexHull(points);
    if (!desc) throw new Error(`convex shape ${shapeIndex}: no hull`);
    return desc;
  }
  throw new Error(`OMI_physics_shape ${shapeIndex}: unsupported type ${shape.type}`);
}

function addColliders(RAPIER, world, gltf, nodeIndex, body, extras) {
  const node = gltf.json.nodes[nodeIndex];
  const mu = extras.quake_friction ?? 0.5, e = extras.quake_restitution ?? 0.0;
  const colliders = [];
  for (const c of node.children || []) {
    const child = gltf.json.nodes[c];
    const col = child.extensions?.OMI_physics_body?.collider;
    if (!col) continue;
    const desc = shapeDesc(RAPIER, gltf, col.shape)
      .setTranslation(...(child.translation || [0, 0, 0]))
      .setRotation(rotationOf(child.rotation))
      .setFriction(Math.sqrt(mu)).setFrictionCombineRule(RAPIER.CoefficientCombineRule.Multiply)
      .setRestitution(e).setRestitutionCombineRule(RAPIER.CoefficientCombineRule.Multiply)
      .setDensity(1.0);
    colliders.push(world.createCollider(desc, body));
  }
  return colliders;
}

function rotationOf(r) {
  const [x, y, z, w] = r || [0, 0, 0, 1];
  return { x, y, z, w };
}

// A node's translation track (times, VEC3 values) from the first animation that moves it; null without one.
function translationTrack(gltf, roomIndex) {
  for (const anim of gltf.json.animations || []) {
    for (const ch of anim.channels) {
      if (ch.target.node === roomIndex && ch.target.path === 'translation') {
        const s = anim.samplers[ch.sampler];
        return { times: readAccessor(gltf, s.input), values: readAccessor(gltf, s.output) };
      }
    }
  }
  return null;
}

export function animationDuration(gltf) {
  let end = 0;
  for (const anim of gltf.json.animations || []) {
    for (const s of anim.samplers) end = Math.max(end, gltf.json.accessors[s.input].max?.[0] ?? 0);
  }
  return end;
}

// Build the Rapier world; returns {world, bodies: [{node, name, body}], room, step(), time}.
export function createLiveWorld(RAPIER, gltf, { stepS = STEP_S, solverIterations = 8 } = {}) {
  const world = new RAPIER.World({ x: 0, y: -GRAVITY, z: 0 });
  world.timestep = stepS;
  world.numSolverIterations = solverIterations;
  const nodes = gltf.json.nodes;
  const bodies = [];
  const driven = [];
  let room = null, roomIndex = -1;
  nodes.forEach((node, i) => {
    const motion = node.extensions?.OMI_physics_body?.motion;
    if (!motion) return;
    const t = node.translation || [0, 0, 0];
    const extras = node.extras || {};
    let desc;
    if (motion.type === 'dynamic') desc = RAPIER.RigidBodyDesc.dynamic();
    else if (motion.type === 'kinematic') desc = RAPIER.RigidBodyDesc.kinematicPositionBased();
    else desc = RAPIER.RigidBodyDesc.fixed();
    desc.setTranslation(t[0], t[1], t[2]).setRotation(rotationOf(node.rotation)).setCanSleep(false);
    const body = world.createRigidBody(desc);
    const colliders = addColliders(RAPIER, world, gltf, i, body, extras);
    if (motion.type === 'dynamic') {
      const volume = colliders.reduce((s, c) => s + c.volume(), 0);
      const mass = motion.mass ?? volume * 500;
      for (const c of colliders) c.setDensity(mass / volume);
      bodies.push({ node: i, name: node.name, body, mass });
    } else if (motion.type === 'kinematic') {
      const track = translationTrack(gltf, i);
      if (track) driven.push({ body, track });              // fixed furniture moves with the building
      if (extras.quake_room) { room = body; roomIndex = i; }
    }
  });
  const sim = {
    world, bodies, room, roomIndex, driven, time: 0, steps: 0, stepS,
    step() {
      sim.time += stepS;
      for (const k of driven) {
        const d = sampleVec3(k.track.times, k.track.values, sim.time);
        k.body.setNextKinematicTranslation({ x: d[0], y: d[1], z: d[2] });
      }
      world.step();
      sim.steps += 1;
    },
    poses() {   // [{node, translation [x,y,z], rotation [x,y,z,w]}] in glTF world axes
      return bodies.map(({ node, body }) => {
        const t = body.translation(), r = body.rotation();
        return { node, translation: [t.x, t.y, t.z], rotation: [r.x, r.y, r.z, r.w] };
      });
    },
  };
  return sim;
}
