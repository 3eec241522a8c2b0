// Run the exported MacFormer graph with onnxruntime-node.
//
//   node predict.mjs MODEL.onnx INPUT_DIR OUTPUT_DIR
//
// INPUT_DIR holds the four graph inputs in the raw format of runtime/array_io.py
// (manifest.json + <name>.bin); the two outputs are written to OUTPUT_DIR the same way.
import { mkdirSync, readFileSync, writeFileSync } from "node:fs";
import path from "node:path";
import ort from "onnxruntime-node";

const [modelPath, inputDir, outputDir] = process.argv.slice(2);
if (!outputDir) {
  console.error("usage: node predict.mjs MODEL.onnx INPUT_DIR OUTPUT_DIR");
  process.exit(2);
}

const manifest = JSON.parse(readFileSync(path.join(inputDir, "manifest.json"), "utf8"));
const feeds = {};
for (const entry of manifest.arrays) {
  const bytes = readFileSync(path.join(inputDir, entry.file));
  const buffer = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.length); // aligned copy
  if (entry.dtype === "float32") {
    feeds[entry.name] = new ort.Tensor("float32", new Float32Array(buffer), entry.shape);
  } else if (entry.dtype === "bool") {
    feeds[entry.name] = new ort.Tensor("bool", new Uint8Array(buffer), entry.shape);
  } else {
    throw new Error(`${entry.name}: unsupported dtype ${entry.dtype}`);
  }
}

const session = await ort.InferenceSession.create(modelPath, { executionProviders: ["cpu"] });
const results = await session.run(feeds);

mkdirSync(outputDir, { recursive: true });
const written = [];
for (const name of session.outputNames) {
  const tensor = results[name];
  writeFileSync(path.join(outputDir, `${name}.bin`), Buffer.from(tensor.data.buffer, tensor.data.byteOffset, tensor.data.byteLength));
  written.push({ name, file: `${name}.bin`, dtype: "float32", shape: tensor.dims });
}
writeFileSync(path.join(outputDir, "manifest.json"), JSON.stringify({ arrays: written }, null, 2) + "\n");
console.log(`wrote ${written.map((w) => `${w.name} [${w.shape.join(", ")}]`).join(", ")} to ${outputDir}`);
