// The GLB container and accessors, read without three.js (browser and node share this file).
// glTF 2.0 spec 4.4 (binary glTF) and 3.6 (accessors); normalised integers are scaled back to [-1, 1].

const COMPONENTS = { 5120: Int8Array, 5121: Uint8Array, 5122: Int16Array, 5123: Uint16Array, 5125: Uint32Array, 5126: Float32Array };
const WIDTH = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4, MAT4: 16 };
const NORMALISE = { 5120: 127, 5121: 255, 5122: 32767, 5123: 65535 };

export function parseGlb(arrayBuffer) {
  const view = new DataView(arrayBuffer);
  if (view.byteLength < 12 || view.getUint32(0, true) !== 0x46546c67 || view.getUint32(4, true) !== 2) {
    throw new Error('not a glTF 2.0 binary file');
  }
  const length = Math.min(view.getUint32(8, true), view.byteLength);
  let offset = 12, json = null, bin = new Uint8Array(0);
  while (offset + 8 <= length) {
    const chunkLength = view.getUint32(offset, true), type = view.getUint32(offset + 4, true);
    const chunk = new Uint8Array(arrayBuffer, offset + 8, chunkLength);
    if (type === 0x4e4f534a) json = JSON.parse(new TextDecoder().decode(chunk));
    else if (type === 0x004e4942) bin = chunk;
    offset += 8 + chunkLength;
  }
  if (!json) throw new Error('GLB without a JSON chunk');
  return { json, bin };
}

// Values of accessor `index` as a Float32Array (count * width), de-interleaved and de-normalised.
export function readAccessor(gltf, index) {
  const acc = gltf.json.accessors[index];
  const Type = COMPONENTS[acc.componentType];
  const width = WIDTH[acc.type];
  const bv = gltf.json.bufferViews[acc.bufferView];
  const start = gltf.bin.byteOffset + (bv.byteOffset || 0) + (acc.byteOffset || 0);
  const item = Type.BYTES_PER_ELEMENT * width;
  const stride = bv.byteStride || item;
  const out = new Float32Array(acc.count * width);
  const scale = acc.normalized ? 1 / NORMALISE[acc.componentType] : 1;
  for (let i = 0; i < acc.count; i++) {
    const row = new Type(gltf.bin.buffer.slice(start + i * stride, start + i * stride + item));
    for (let k = 0; k < width; k++) out[i * width + k] = Math.max(row[k] * scale, acc.normalized ? -1 : -Infinity);
  }
  return out;
}

// Linear interpolation of a VEC3 sampler at time t (clamped at both ends).
export function sampleVec3(times, values, t) {
  const n = times.length;
  if (t <= times[0]) return [values[0], values[1], values[2]];
  if (t >= times[n - 1]) return [values[3 * n - 3], values[3 * n - 2], values[3 * n - 1]];
  let lo = 0, hi = n - 1;
  while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (times[mid] <= t) lo = mid; else hi = mid; }
  const u = (t - times[lo]) / (times[hi] - times[lo]);
  return [0, 1, 2].map((k) => values[3 * lo + k] + u * (values[3 * hi + k] - values[3 * lo + k]));
}
