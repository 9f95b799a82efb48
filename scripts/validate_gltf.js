// Validate a .glb / .gltf with the Khronos glTF Validator (npm package gltf-validator).
// Usage: NODE_PATH=<dir>/node_modules node scripts/validate_gltf.js FILE
// Prints the validator's JSON report on stdout; exit 0 without errors, 1 with errors, 2 on failure.
const fs = require('fs');
const path = require('path');
const validator = require('gltf-validator');

const file = process.argv[2];
if (!file) {
  console.error('usage: node validate_gltf.js FILE');
  process.exit(2);
}
const data = new Uint8Array(fs.readFileSync(file));
validator.validateBytes(data, {
  uri: path.basename(file),
  maxIssues: 1000,
  // external resources (.gltf with .bin files) are read next to the file
  externalResourceFunction: (uri) => new Promise((resolve, reject) => {
    fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)), (err, buf) => {
      if (err) reject(err.toString()); else resolve(new Uint8Array(buf));
    });
  }),
}).then((report) => {
  process.stdout.write(JSON.stringify(report) + '\n');
  process.exit(report.issues.numErrors > 0 ? 1 : 0);
}).catch((err) => {
  console.error('validation failed: ' + err);
  process.exit(2);
});
