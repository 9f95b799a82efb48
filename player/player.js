// Quake Room web player: plays an experience folder (experience.glb + audio) baked, or simulates it live.
//
// URL parameters: src=<folder URL> (default "experience/", as `quake serve` lays it out), mode=baked|live,
// autoplay=1 (start without a click where the browser allows sound), exposure=<factor>.
// The animation is slaved to the audio clock (Web Audio), so picture and sound cannot drift apart; live mode
// steps Rapier at 120 Hz up to that clock.  window.quakePlayer exposes the state the browser tests read.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { VRButton } from 'three/addons/webxr/VRButton.js';
import { parseGlb } from './glb.js';
import { animationDuration, createLiveWorld } from './live_physics.js';

const params = new URLSearchParams(location.search);
const base = (params.get('src') || 'experience/').replace(/\/?$/, '/');
const mode = params.get('mode') === 'live' ? 'live' : 'baked';
const PHYSICS_BUDGET_MS = 50;   // per frame: a slow renderer lets the physics lag (reported) rather than stall

const state = window.quakePlayer = {
  mode, ready: false, playing: false, finished: false, frames: 0, duration: 0, animTime: 0, audioTime: null,
  clock: null, syncMaxS: 0, simLagMaxS: 0, steps: 0, stepMs: { n: 0, mean: 0, max: 0 }, errors: [],
  fps: 60, frameTimes: [], audioSource: null, audioDuration: null,
};
const $ = (id) => document.getElementById(id);
function fail(message) {
  state.errors.push(message);
  $('error').textContent = state.errors.join('\n');
  console.error(message);
}
window.addEventListener('error', (e) => fail(String(e.message || e)));
window.addEventListener('unhandledrejection', (e) => fail(String(e.reason?.message || e.reason)));
document.querySelectorAll('input[name=mode]').forEach((r) => {
  r.checked = r.value === mode;
  r.addEventListener('change', () => { params.set('mode', r.value); location.search = params.toString(); });
});

const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
renderer.setSize(window.innerWidth, window.innerHeight);
renderer.outputColorSpace = THREE.SRGBColorSpace;
renderer.toneMapping = THREE.ACESFilmicToneMapping;
renderer.xr.enabled = true;
document.body.appendChild(renderer.domElement);
const world = new THREE.Scene();
world.background = new THREE.Color(0x202020);

async function fetchBytes(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r.arrayBuffer();
}

// Illuminance at a point from the glTF's punctual lights (lux, ignoring the cosine): sets the exposure, since
// the lights carry physical intensities (candela) and a real room is metres from lamps of hundreds of cd.
function illuminanceAt(root, point) {
  let e = 0;
  root.traverse((o) => {
    if (o.isPointLight || o.isSpotLight) {
      const p = new THREE.Vector3();
      o.getWorldPosition(p);
      e += o.intensity / Math.max(p.distanceToSquared(point), 0.25);
    }
  });
  return e;
}

async function load() {
  const file = mode === 'live' ? 'experience_live.glb' : 'experience.glb';
  $('status').textContent = `loading ${base}${file}…`;
  const bytes = await fetchBytes(base + file);
  const gltf = await new GLTFLoader().parseAsync(bytes.slice(0), base);
  const json = gltf.parser.json;
  world.add(gltf.scene);
  const extras = json.extras || {};
  state.fps = extras.quake?.fps || 60;
  state.duration = animationDuration({ json });
  $('title').textContent = `${mode} · intensity ${extras.quake?.achieved_intensity ?? '?'}`;

  // the viewer's automatic pose: the glTF camera (translation animated with the head shake)
  let camera = gltf.cameras[0];
  if (!camera) {
    camera = new THREE.PerspectiveCamera(70, 1, 0.05, 100);
    const v = extras.viewer || {};
    camera.position.fromArray(v.position || [0, 1.2, 0]);
    world.add(camera);
  }
  camera.near = 0.05;
  const baseQuaternion = camera.quaternion.clone();
  const look = { yaw: 0, pitch: 0 };
  const resize = () => {
    camera.aspect = window.innerWidth / window.innerHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(window.innerWidth, window.innerHeight);
  };
  window.addEventListener('resize', resize);
  resize();
  let drag = null;
  renderer.domElement.addEventListener('pointerdown', (e) => { drag = [e.clientX, e.clientY]; });
  window.addEventListener('pointerup', () => { drag = null; });
  window.addEventListener('pointermove', (e) => {
    if (!drag) return;
    look.yaw -= (e.clientX - drag[0]) * 0.005;
    look.pitch = Math.max(-1.4, Math.min(1.4, look.pitch - (e.clientY - drag[1]) * 0.005));
    drag = [e.clientX, e.clientY];
  });
  renderer.domElement.addEventListener('wheel', (e) => {
    camera.fov = Math.max(20, Math.min(100, camera.fov + e.deltaY * 0.02));
    camera.updateProjectionMatrix();
  }, { passive: true });

  const eye = new THREE.Vector3();
  camera.getWorldPosition(eye);
  const lux = illuminanceAt(gltf.scene, eye);
  renderer.toneMappingExposure = Number(params.get('exposure') || 1) * (lux > 0 ? 1.2 / lux : 1);
  world.add(new THREE.HemisphereLight(0xffffff, 0x999999, 0.3 * Math.max(lux, 1)));  // the room's bounce light

  const mixer = new THREE.AnimationMixer(gltf.scene);
  for (const clip of gltf.animations) {
    const action = mixer.clipAction(clip);
    action.setLoop(THREE.LoopOnce, 1);
    action.clampWhenFinished = true;
    action.play();
  }
  mixer.setTime(0);

  // live physics: Rapier from the OMI extensions, bodies mapped to the loader's objects by node index
  let sim = null;
  const bodyObjects = new Map();
  if (mode === 'live') {
    const RAPIER = (await import('@dimforge/rapier3d-compat')).default;
    await RAPIER.init();
    sim = createLiveWorld(RAPIER, parseGlb(bytes));
    gltf.scene.traverse((o) => {
      const a = gltf.parser.associations.get(o);
      if (a && a.nodes !== undefined) bodyObjects.set(a.nodes, o);
    });
  }

  // XR: the headset's pose is relative to a dolly that follows the viewer's floor point and head shake
  const dolly = new THREE.Group();
  const xrCamera = new THREE.PerspectiveCamera(70, 1, 0.05, 100);
  dolly.add(xrCamera);
  const eyeHeight = extras.viewer?.eye_height || 1.2;
  const forward = extras.viewer?.forward || [0, 0, -1];
  dolly.rotation.y = Math.atan2(-forward[0], -forward[2]);   // the headset's -Z along the viewer's heading
  world.add(dolly);
  if ('xr' in navigator) document.body.appendChild(VRButton.createButton(renderer));

  // audio: the mix the glTF's KHR_audio_emitter names (audio.mp3), the lossless audio.wav as a fallback
  const audioUri = json.extensions?.KHR_audio_emitter?.audio?.[0]?.uri || 'audio.wav';
  let audio = null;
  async function startAudio() {
    const ctx = new AudioContext({ latencyHint: 'interactive' });
    let buffer;
    try {
      buffer = await ctx.decodeAudioData(await fetchBytes(base + audioUri));
      state.audioSource = audioUri;
    } catch (err) {
      fail(`audio: ${audioUri} did not decode (${err.message}); playing audio.wav`);
      buffer = await ctx.decodeAudioData(await fetchBytes(base + 'audio.wav'));
      state.audioSource = 'audio.wav';
    }
    state.audioDuration = buffer.duration;
    const src = ctx.createBufferSource();
    src.buffer = buffer;
    src.connect(ctx.destination);
    if (ctx.state !== 'running') await ctx.resume();
    const t0 = ctx.currentTime + 0.1;
    src.start(t0);
    audio = { ctx, t0, duration: buffer.duration };
  }
  const wallStart = { t: null };
  function clockNow() {   // seconds of the experience being heard now
    if (audio) {
      const ts = audio.ctx.getOutputTimestamp ? audio.ctx.getOutputTimestamp() : null;
      let heard = audio.ctx.currentTime - (audio.ctx.outputLatency || audio.ctx.baseLatency || 0);
      if (ts && ts.contextTime > 0 && ts.performanceTime > 0) heard = ts.contextTime + (performance.now() - ts.performanceTime) / 1000;
      state.clock = 'audio';
      return Math.max(0, heard - audio.t0);
    }
    state.clock = 'wall';
    if (wallStart.t === null) wallStart.t = performance.now();
    return (performance.now() - wallStart.t) / 1000;
  }

  async function play() {
    if (state.playing) return;
    $('play').disabled = true;
    try { await startAudio(); } catch (err) { fail(`audio: ${err.message}; playing without sound`); }
    state.playing = true;
  }
  $('play').addEventListener('click', play);
  $('play').disabled = false;

  let last = performance.now();
  renderer.setAnimationLoop(() => {
    const now = performance.now();
    state.frameTimes.push(now - last);
    if (state.frameTimes.length > 120) state.frameTimes.shift();
    last = now;
    if (state.playing && !state.finished) {
      const t = Math.min(clockNow(), state.duration);
      if (audio) {   // the same instant by the other estimate of what is being heard (currentTime less latency)
        state.audioTime = audio.ctx.currentTime - (audio.ctx.outputLatency || audio.ctx.baseLatency || 0) - audio.t0;
        if (state.audioTime > 0 && t < state.duration) {
          state.syncMaxS = Math.max(state.syncMaxS, Math.abs(state.audioTime - t));
        }
      }
      if (sim) {
        const budgetEnd = performance.now() + PHYSICS_BUDGET_MS;
        while (sim.time + sim.stepS / 2 <= t && performance.now() < budgetEnd) {
          const s0 = performance.now();
          sim.step();
          const ms = performance.now() - s0;
          const st = state.stepMs;
          st.mean = (st.mean * st.n + ms) / (st.n + 1);
          st.n += 1;
          st.max = Math.max(st.max, ms);
        }
        state.steps = sim.steps;
        state.simLagMaxS = Math.max(state.simLagMaxS, t - sim.time);
        for (const p of sim.poses()) {
          const o = bodyObjects.get(p.node);
          if (o) { o.position.fromArray(p.translation); o.quaternion.fromArray(p.rotation); }
        }
      }
      mixer.setTime(t);
      state.animTime = t;
      if (t >= state.duration) state.finished = true;
    }
    camera.quaternion.copy(baseQuaternion)
      .multiply(new THREE.Quaternion().setFromEuler(new THREE.Euler(look.pitch, look.yaw, 0, 'YXZ')));
    camera.getWorldPosition(dolly.position);
    dolly.position.y -= eyeHeight;
    renderer.render(world, renderer.xr.isPresenting ? xrCamera : camera);
    state.frames += 1;
    const fr = state.frameTimes.reduce((a, b) => a + b, 0) / state.frameTimes.length;
    $('status').textContent =
      `${state.playing ? (state.finished ? 'finished' : 'playing') : 'ready: press Play'}  ` +
      `t ${state.animTime.toFixed(2)} / ${state.duration.toFixed(1)} s  ${(1000 / fr).toFixed(0)} fps\n` +
      `clock ${state.clock || '-'}  audio-picture ${(1000 * state.syncMaxS).toFixed(1)} ms max` +
      (sim ? `\nphysics ${state.steps} steps, ${state.stepMs.mean.toFixed(2)} ms/step mean, ` +
             `${state.stepMs.max.toFixed(1)} max, lag ${(1000 * state.simLagMaxS).toFixed(0)} ms` : '');
  });
  state.ready = true;
  if (params.get('autoplay') === '1') play();
}

load().catch((err) => fail(`cannot load the experience: ${err.message}`));
