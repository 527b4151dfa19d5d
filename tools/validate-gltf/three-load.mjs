#!/usr/bin/env node
// Loads a GLB with three.js's GLTFLoader (as a web front-end would) and prints what three
// sees as JSON: per mesh its vertex count and morphTargetDictionary, and the animation
// clips. Textures are not decoded (Node has no image decoder); everything else is.
//
// Usage: node tools/validate-gltf/three-load.mjs FILE.glb

import { readFile } from "node:fs/promises";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";

const file = process.argv[2];
if (!file) {
  console.error("usage: node three-load.mjs FILE.glb");
  process.exit(2);
}

// GLTFLoader decodes embedded images through the DOM; without one, make texture loads
// fail quietly (three logs and carries on) rather than print a warning per image.
globalThis.self ??= globalThis;
for (const level of ["warn", "error"]) {
  const log = console[level];
  console[level] = (...args) => {
    if (!String(args[0]).includes("Couldn't load texture")) log(...args);
  };
}

const bytes = await readFile(file);
const buffer = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength);
const gltf = await new GLTFLoader().parseAsync(buffer, "");

const meshes = [];
gltf.scene.traverse((object) => {
  if (object.isMesh) {
    meshes.push({
      name: object.name,
      vertices: object.geometry.attributes.position.count,
      morphTargets: Object.keys(object.morphTargetDictionary ?? {}),
      morphTargetInfluences: object.morphTargetInfluences?.length ?? 0,
    });
  }
});
const animations = gltf.animations.map((clip) => ({
  name: clip.name,
  duration: clip.duration,
  tracks: clip.tracks.map((t) => t.name),
}));
console.log(JSON.stringify({ meshes, animations }));
