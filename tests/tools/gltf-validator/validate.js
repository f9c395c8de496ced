// Print the Khronos glTF validator's report of one .glb as JSON: node validate.js FILE.glb
const validator = require("gltf-validator");
const fs = require("fs");

const data = new Uint8Array(fs.readFileSync(process.argv[2]));
validator.validateBytes(data)
  .then((report) => console.log(JSON.stringify(report.issues)))
  .catch((e) => { console.error(String(e)); process.exit(2); });
