// Run a markerdepth model file in onnxruntime-node (or onnxruntime-web's wasm backend) on
// feeds written by Python, and write every output back. Used by tests/test_node_runtime.py and
// benchmarks/bench_js_runtimes.py.
//
//   node run_model.js node|web MANIFEST.json OUT_DIR
//
// MANIFEST: {"model": path, "runs": [{"feeds": {name: {"dtype": "float32"|"int64", "shape": [...],
//            "file": path of raw little-endian values}}, "outputs": [names]}]}
// OUT_DIR/result.json: {"inputs": [the session's input names], "metadata": {the markerdepth metadata},
//            "runs": [{"ms": time, name: {"dtype", "shape", "file"}}]}, each output's values in
//            OUT_DIR/run<i>_<name>.bin.
"use strict";
const fs = require("fs");
const path = require("path");

// The model file's metadata (ModelProto field 14, metadata_props: key = field 1, value = field 2)
// read straight from the protobuf bytes, without an ONNX library: docs/model_file.md.
function readMetadata(buf, key) {
  let pos = 0;
  function varint(end) {
    let v = 0n, shift = 0n;
    for (;;) {
      if (pos >= end) throw new Error("truncated varint");
      const b = buf[pos++];
      v |= BigInt(b & 0x7f) << shift;
      if (!(b & 0x80)) return v;
      shift += 7n;
    }
  }
  function skip(wire, end) {
    if (wire === 0) varint(end);
    else if (wire === 1) pos += 8;
    else if (wire === 2) { const n = Number(varint(end)); pos += n; }  // (not pos += varint(): pos is read first)
    else if (wire === 5) pos += 4;
    else throw new Error(`wire type ${wire}`);
  }
  while (pos < buf.length) {
    const tag = varint(buf.length), field = Number(tag >> 3n), wire = Number(tag & 7n);
    if (field === 14 && wire === 2) {
      const len = Number(varint(buf.length)), end = pos + len;
      let k = null, v = null;
      while (pos < end) {
        const t = varint(end), f = Number(t >> 3n), w = Number(t & 7n);
        if ((f === 1 || f === 2) && w === 2) {
          const n = Number(varint(end));
          const s = buf.toString("utf8", pos, pos + n);
          pos += n;
          if (f === 1) k = s; else v = s;
        } else skip(w, end);
      }
      if (k === key) return JSON.parse(v);
    } else skip(wire, buf.length);
  }
  return null;
}

async function main() {
  const [backend, manifestPath, outDir] = process.argv.slice(2);
  if (!["node", "web"].includes(backend) || !manifestPath || !outDir) {
    console.error("usage: node run_model.js node|web MANIFEST.json OUT_DIR");
    process.exit(2);
  }
  const ort = require(backend === "node" ? "onnxruntime-node" : "onnxruntime-web");
  if (backend === "web") {
    ort.env.wasm.numThreads = 1;
  }
  const manifest = JSON.parse(fs.readFileSync(manifestPath, "utf8"));
  const opts = backend === "node" ? { executionProviders: ["cpu"], intraOpNumThreads: 1 } : { executionProviders: ["wasm"] };
  const bytes = fs.readFileSync(manifest.model);
  const session = await ort.InferenceSession.create(bytes, opts);
  const result = { inputs: session.inputNames, outputs: session.outputNames, metadata: readMetadata(bytes, "markerdepth"),
                   runs: [] };
  fs.mkdirSync(outDir, { recursive: true });
  for (let i = 0; i < manifest.runs.length; i++) {
    const run = manifest.runs[i];
    const feeds = {};
    for (const [name, f] of Object.entries(run.feeds)) {
      const buf = fs.readFileSync(f.file);
      const ab = buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength);
      const data = f.dtype === "int64" ? new BigInt64Array(ab) : new Float32Array(ab);
      feeds[name] = new ort.Tensor(f.dtype, data, f.shape);
    }
    const t0 = process.hrtime.bigint();
    const out = await session.run(feeds, run.outputs);
    const ms = Number(process.hrtime.bigint() - t0) / 1e6;
    const entry = { ms };
    for (const name of run.outputs) {
      const t = out[name];
      const file = path.join(outDir, `run${i}_${name.replace(/[^A-Za-z0-9_]/g, "_")}.bin`);
      fs.writeFileSync(file, Buffer.from(t.data.buffer, t.data.byteOffset, t.data.byteLength));
      entry[name] = { dtype: t.type, shape: t.dims, file };
    }
    result.runs.push(entry);
  }
  fs.writeFileSync(path.join(outDir, "result.json"), JSON.stringify(result));
}

main().catch((e) => {
  console.error(String(e && e.stack ? e.stack : e));
  process.exit(1);
});
