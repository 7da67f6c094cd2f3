#!/usr/bin/env node
// Validates one .gltf or .glb file with the Khronos glTF validator (the pinned npm package of
// this folder) and prints its JSON report on stdout. Used by tests/gltf_validator.py.
//
//     node tools/gltf_validator/validate.js FILE
//
// Exit codes: 0 a report was printed (whatever it says: the caller judges its issues), 1 the
// validator could not read the file at all (not glTF, unreadable), 2 wrong arguments.
"use strict";

const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

async function main(argv) {
  if (argv.length !== 1) {
    console.error("usage: validate.js FILE.gltf|FILE.glb");
    return 2;
  }
  const file = path.resolve(argv[0]);
  const bytes = new Uint8Array(fs.readFileSync(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    // Every issue, not the default first 100: a test names the codes it sees.
    maxIssues: 0,
    // Reports differ only in what they say, not when they were made.
    writeTimestamp: false,
    // A .gltf's buffers and images beside it (a .glb carries its own).
    externalResourceFunction: (uri) =>
      fs.promises.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))),
  });
  process.stdout.write(JSON.stringify(report, null, 2) + "\n");
  return 0;
}

main(process.argv.slice(2)).then(
  (code) => {
    process.exitCode = code;
  },
  (error) => {
    console.error(`cannot validate ${process.argv[2]}: ${error}`);
    process.exitCode = 1;
  },
);
