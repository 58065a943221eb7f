// reflectrig view: relights a field in the browser. The server sends the field once as two
// textures (see src/view/gpu.rs) and, for each lighting, its cut wavelet coefficients and
// what the specular lobes add to their pixels (integrated on the server); a fragment shader
// sums each pixel's coefficients times the lighting's, plus its lobes, into a float frame,
// and a second pass applies the exposure and the display's transfer function. Without
// WebGL2 (or float render targets) the page shows frames relit by the server instead.
"use strict";

const base = location.pathname.endsWith("/") ? location.pathname : location.pathname + "/";
const $ = (id) => document.getElementById(id);
const hash = new URLSearchParams(location.hash.slice(1));

const state = {
  kind: "dir",
  theta: 30, phi: 45,
  azimuth: 0, width: 11.25,
  map: null, rotation: 0,
  base: Number(hash.get("exposure")) > 0 ? Number(hash.get("exposure")) : null, // null: auto from the next frame
  stops: 0,
  display: hash.get("display") === "linear" ? "linear" : "srgb",
  zoom: Number(hash.get("zoom")) >= 1 ? Math.floor(Number(hash.get("zoom"))) : null, // null: fit the page
};
if (hash.has("light")) parseLight(hash.get("light"));

function parseLight(spec) {
  const p = spec.split(":");
  if (p[0] === "dir" && p.length === 3) Object.assign(state, { kind: "dir", theta: +p[1], phi: +p[2] });
  else if (p[0] === "sliver" && p.length === 3) Object.assign(state, { kind: "sliver", azimuth: +p[1], width: +p[2] });
  else if (p[0] === "env" && p.length >= 2) Object.assign(state, { kind: "env", map: p[1], rotation: p.length > 2 ? +p[2] : 0 });
}

function lightSpec() {
  if (state.kind === "dir") return `dir:${state.theta.toFixed(3)}:${state.phi.toFixed(3)}`;
  if (state.kind === "sliver") return `sliver:${state.azimuth}:${state.width}`;
  return `env:${state.map}:${state.rotation}`;
}

function exposure() { return (state.base ?? 1) * Math.pow(2, state.stops); }

function status(text) { $("status").textContent = text; }
function message(text) { const m = $("message"); m.textContent = text; m.style.display = "block"; }

async function fetchOk(url) {
  const r = await fetch(base + url);
  if (!r.ok) throw new Error(`${url}: ${r.status} ${await r.text()}`);
  return r;
}

// Reads a response's body with progress (the field's textures can be hundreds of MB).
async function download(url, what) {
  const r = await fetchOk(url);
  const total = Number(r.headers.get("content-length")) || 0;
  const reader = r.body.getReader();
  const out = total ? new Uint8Array(total) : null;
  const parts = [];
  let got = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    if (out) out.set(value, got); else parts.push(value);
    got += value.length;
    status(`loading ${what}: ${(got / 1e6).toFixed(1)}${total ? " of " + (total / 1e6).toFixed(1) : ""} MB`);
  }
  if (out) return out.buffer;
  const all = new Uint8Array(got);
  let at = 0;
  for (const p of parts) { all.set(p, at); at += p.length; }
  return all.buffer;
}

// ---- the GPU path ----

const SUM = `#version 300 es
precision highp float; precision highp int;
uniform highp usampler2D pixels;
uniform highp usampler2DArray coefficients;
uniform highp sampler2D lighting;
uniform highp sampler2D lobes;
uniform uint layerWidth, layerRows, lightingWidth, lobeWidth;
out vec4 result;
void main() {
  uvec4 px = texelFetch(pixels, ivec2(gl_FragCoord.xy), 0);
  uint perLayer = layerWidth * layerRows;
  vec3 acc = vec3(0.0);
  for (uint k = 0u; k < px.y; ++k) {
    uint i = px.x + k;
    uint layer = i / perLayer;
    uint r = i - layer * perLayer;
    uvec4 c = texelFetch(coefficients, ivec3(int(r % layerWidth), int(r / layerWidth), int(layer)), 0);
    vec3 v = vec3(unpackHalf2x16(c.y).x, unpackHalf2x16(c.z).x, unpackHalf2x16(c.w).x);
    acc += v * texelFetch(lighting, ivec2(int(c.x % lightingWidth), int(c.x / lightingWidth)), 0).rgb;
  }
  vec3 lobe = vec3(0.0);
  if (px.w > 0u) lobe = texelFetch(lobes, ivec2(int((px.w - 1u) % lobeWidth), int((px.w - 1u) / lobeWidth)), 0).rgb;
  result = vec4(acc * uintBitsToFloat(px.z) + lobe, 1.0);
}`;

const SHOW = `#version 300 es
precision highp float; precision highp int;
uniform highp sampler2D frame;
uniform float exposure;
uniform bool srgb;
uniform int rows, zoom;
out vec4 color;
void main() {
  ivec2 p = ivec2(gl_FragCoord.xy) / zoom;
  p.y = rows - 1 - p.y; // image row 0 at the top
  vec3 v = clamp(texelFetch(frame, p, 0).rgb * exposure, 0.0, 1.0);
  if (srgb) v = mix(12.92 * v, 1.055 * pow(v, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, v));
  color = vec4(v, 1.0);
}`;

const QUAD = `#version 300 es
void main() { gl_Position = vec4(vec2(gl_VertexID & 1, gl_VertexID >> 1) * 4.0 - 1.0, 0.0, 1.0); }`;

function program(gl, fragment) {
  const p = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, QUAD], [gl.FRAGMENT_SHADER, fragment]]) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(s));
    gl.attachShader(p, s);
  }
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error("program: " + gl.getProgramInfoLog(p));
  return p;
}

function texture(gl, target, unit) {
  const t = gl.createTexture();
  gl.activeTexture(gl.TEXTURE0 + unit);
  gl.bindTexture(target, t);
  gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  return t;
}

class Gpu {
  constructor(gl, meta, pixels, coefficients) {
    this.gl = gl;
    this.meta = meta;
    const { width, height } = meta;
    const side = gl.getParameter(gl.MAX_TEXTURE_SIZE), layers = gl.getParameter(gl.MAX_ARRAY_TEXTURE_LAYERS);
    if (width > side || height > side) throw new Error(`the image is ${width} × ${height}; this GPU's textures have sides of at most ${side}`);
    if (meta.texture.layers > layers) throw new Error(`the coefficients need ${meta.texture.layers} texture layers; this GPU has ${layers}`);
    if (meta.lobes.rows > side) throw new Error(`the ${meta.lobes.pixels} pixels with specular lobes need a texture of ${meta.lobes.rows} rows; this GPU's textures have sides of at most ${side}`);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    texture(gl, gl.TEXTURE_2D, 0);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32UI, width, height, 0, gl.RGBA_INTEGER, gl.UNSIGNED_INT, new Uint32Array(pixels));
    const t = meta.texture;
    texture(gl, gl.TEXTURE_2D_ARRAY, 1);
    gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGBA16UI, t.width, t.rows, t.layers, 0, gl.RGBA_INTEGER, gl.UNSIGNED_SHORT, new Uint16Array(coefficients));
    const l = meta.lighting;
    this.light = new Float32Array(4 * l.width * l.rows);
    this.onePixel = new Uint8Array(4);
    this.lightingTexture = texture(gl, gl.TEXTURE_2D, 2);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, l.width, l.rows, 0, gl.RGBA, gl.FLOAT, this.light);
    const b = meta.lobes;
    this.lobes = new Float32Array(4 * b.width * b.rows);
    this.lobeTexture = texture(gl, gl.TEXTURE_2D, 4);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, b.width, b.rows, 0, gl.RGBA, gl.FLOAT, this.lobes);
    this.frameTexture = texture(gl, gl.TEXTURE_2D, 3);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, width, height, 0, gl.RGBA, gl.FLOAT, null);
    this.fbo = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.fbo);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, this.frameTexture, 0);
    if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE) throw new Error("no float render target");
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    this.sum = program(gl, SUM);
    gl.useProgram(this.sum);
    gl.uniform1i(gl.getUniformLocation(this.sum, "pixels"), 0);
    gl.uniform1i(gl.getUniformLocation(this.sum, "coefficients"), 1);
    gl.uniform1i(gl.getUniformLocation(this.sum, "lighting"), 2);
    gl.uniform1i(gl.getUniformLocation(this.sum, "lobes"), 4);
    gl.uniform1ui(gl.getUniformLocation(this.sum, "lobeWidth"), b.width);
    gl.uniform1ui(gl.getUniformLocation(this.sum, "layerWidth"), t.width);
    gl.uniform1ui(gl.getUniformLocation(this.sum, "layerRows"), t.rows);
    gl.uniform1ui(gl.getUniformLocation(this.sum, "lightingWidth"), l.width);
    this.show = program(gl, SHOW);
    gl.useProgram(this.show);
    gl.uniform1i(gl.getUniformLocation(this.show, "frame"), 3);
    gl.uniform1i(gl.getUniformLocation(this.show, "rows"), height);
    gl.bindVertexArray(gl.createVertexArray());
    const error = gl.getError();
    if (error !== gl.NO_ERROR) throw new Error(error === gl.OUT_OF_MEMORY ? "the GPU has no memory for the field's textures" : `WebGL error ${error}`);
  }

  // Relights into the float frame under the cut lighting and the lobes' values (the
  // server's bytes: see `lighting` in src/view/field.rs).
  relight(bytes) {
    const gl = this.gl;
    const view = new DataView(bytes);
    const n = view.getUint32(0, true);
    this.light.fill(0);
    for (let k = 0; k < n; k++) {
      const at = 4 + 16 * k, i = view.getUint32(at, true);
      for (let c = 0; c < 3; c++) this.light[4 * i + c] = view.getFloat32(at + 4 + 4 * c, true);
    }
    const l = this.meta.lighting;
    gl.activeTexture(gl.TEXTURE2);
    gl.bindTexture(gl.TEXTURE_2D, this.lightingTexture);
    gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, l.width, l.rows, gl.RGBA, gl.FLOAT, this.light);
    const after = 4 + 16 * n, m = view.getUint32(after, true);
    if (m !== this.meta.lobes.pixels) throw new Error(`the server sent ${m} pixels' lobes for a field of ${this.meta.lobes.pixels}`);
    if (m > 0) {
      for (let k = 0; k < m; k++) {
        for (let c = 0; c < 3; c++) this.lobes[4 * k + c] = view.getFloat32(after + 4 + 12 * k + 4 * c, true);
      }
      const b = this.meta.lobes;
      gl.activeTexture(gl.TEXTURE4);
      gl.bindTexture(gl.TEXTURE_2D, this.lobeTexture);
      gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, b.width, b.rows, gl.RGBA, gl.FLOAT, this.lobes);
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.fbo);
    gl.viewport(0, 0, this.meta.width, this.meta.height);
    gl.useProgram(this.sum);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  // The white of the float frame, as `relight` picks it for its PNG frames: the 99th
  // percentile of the lit pixels' largest channel.
  white() {
    const gl = this.gl, { width, height } = this.meta;
    const data = new Float32Array(4 * width * height);
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.fbo);
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.FLOAT, data);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    const lum = [];
    for (let p = 0; p < width * height; p++) {
      const m = Math.max(data[4 * p], data[4 * p + 1], data[4 * p + 2]);
      if (m > 0) lum.push(m);
    }
    lum.sort((a, b) => a - b);
    return Math.max(lum.length ? lum[Math.floor(lum.length * 99 / 100)] : 1, 1e-12);
  }

  display(zoom) {
    const gl = this.gl;
    gl.viewport(0, 0, gl.canvas.width, gl.canvas.height);
    gl.useProgram(this.show);
    gl.uniform1f(gl.getUniformLocation(this.show, "exposure"), exposure());
    gl.uniform1i(gl.getUniformLocation(this.show, "srgb"), state.display === "srgb" ? 1 : 0);
    gl.uniform1i(gl.getUniformLocation(this.show, "zoom"), zoom);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    // One pixel read back waits for the frame (finish() need not): the time shown is the
    // GPU's, and the next lighting is not asked for before this one is on screen.
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, this.onePixel);
  }
}

// ---- the page ----

let meta = null, gpu = null, zoom = 1;
let inFlight = false, pending = false, frames = 0;

function rendered() {
  frames += 1;
  document.body.dataset.frames = String(frames);
  document.body.dataset.light = lightSpec();
  document.body.dataset.exposure = String(exposure());
}

// One request at a time, the latest lighting next: the page keeps up with the pointer
// however slow the server or the GPU is, by skipping the lightings it could not show.
async function relight() {
  if (inFlight) { pending = true; return; }
  inFlight = true;
  try {
    do {
      pending = false;
      const spec = lightSpec();
      const t0 = performance.now();
      if (gpu) {
        const r = await fetchOk(`lighting?light=${encodeURIComponent(spec)}&cut=${meta.cut}`);
        const bytes = await r.arrayBuffer();
        const t1 = performance.now();
        gpu.relight(bytes);
        if (state.base === null) state.base = 1 / gpu.white();
        gpu.display(zoom);
        const kept = new DataView(bytes).getUint32(0, true);
        status(`${spec}\n${kept} of ${r.headers.get("x-candidates")} lighting coefficients kept (estimated error ${(100 * Number(r.headers.get("x-estimate"))).toFixed(3)} %)\nlighting ${(t1 - t0).toFixed(0)} ms, GPU ${(performance.now() - t1).toFixed(0)} ms`);
      } else {
        await serverFrame(spec);
        status(`${spec}\nrelit by the server in ${(performance.now() - t0).toFixed(0)} ms`);
      }
      rendered();
    } while (pending);
  } catch (e) {
    message(String(e));
  } finally {
    inFlight = false;
  }
}

function serverFrame(spec) {
  const img = $("served");
  const e = state.base === null ? "auto" : String(exposure());
  return new Promise((resolve, reject) => {
    img.onload = resolve;
    img.onerror = () => reject(new Error("the server could not relight this lighting"));
    img.src = `${base}frame.png?light=${encodeURIComponent(spec)}&cut=${meta.cut}&exposure=${e}&display=${state.display}`;
  });
}

// Display changes need no new lighting on the GPU, only the second pass.
function redisplay() {
  $("stops-value").textContent = state.stops.toFixed(1);
  if (gpu) { gpu.display(zoom); rendered(); } else relight();
}

function drawHemisphere() {
  const c = $("hemisphere"), g = c.getContext("2d"), r = c.width / 2 - 4;
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = "#555";
  for (const t of [30, 60, 90]) { g.beginPath(); g.arc(c.width / 2, c.height / 2, r * t / 90, 0, 2 * Math.PI); g.stroke(); }
  g.fillStyle = "#888";
  g.fillText("φ 0°", c.width - 28, c.height / 2 - 4);
  g.fillText("90°", c.width / 2 + 3, 12);
  const rho = r * state.theta / 90, phi = state.phi * Math.PI / 180;
  g.fillStyle = "#fd5";
  g.beginPath(); g.arc(c.width / 2 + rho * Math.cos(phi), c.height / 2 - rho * Math.sin(phi), 6, 0, 2 * Math.PI); g.fill();
  $("direction").textContent = `θ ${state.theta.toFixed(1)}°, φ ${state.phi.toFixed(1)}°`;
}

// The widget is the hemisphere seen from above, the zenith angle proportional to the
// distance from the centre.
function pointAt(ev) {
  const c = $("hemisphere"), box = c.getBoundingClientRect(), r = c.width / 2 - 4;
  const x = (ev.clientX - box.left) * c.width / box.width - c.width / 2;
  const y = c.height / 2 - (ev.clientY - box.top) * c.height / box.height;
  state.theta = Math.min(90, 90 * Math.hypot(x, y) / r);
  state.phi = ((Math.atan2(y, x) * 180 / Math.PI) + 360) % 360;
  drawHemisphere();
  relight();
}

function showKind() {
  for (const k of ["dir", "sliver", "env"]) $(`${k}-controls`).classList.toggle("hidden", state.kind !== k);
  document.querySelector(`input[name=kind][value=${state.kind}]`).checked = true;
}

function wire() {
  const h = $("hemisphere");
  let dragging = false;
  h.addEventListener("pointerdown", (ev) => { dragging = true; h.setPointerCapture(ev.pointerId); pointAt(ev); });
  h.addEventListener("pointermove", (ev) => { if (dragging) pointAt(ev); });
  h.addEventListener("pointerup", () => { dragging = false; });
  for (const input of document.querySelectorAll("input[name=kind]")) {
    input.addEventListener("change", () => { state.kind = input.value; showKind(); relight(); });
  }
  const slider = (id, key) => {
    const el = $(id);
    el.value = state[key];
    $(`${id}-value`).textContent = state[key];
    el.addEventListener("input", () => { state[key] = Number(el.value); $(`${id}-value`).textContent = el.value; relight(); });
  };
  slider("azimuth", "azimuth");
  slider("width", "width");
  slider("rotation", "rotation");
  $("env-map").addEventListener("change", () => { state.map = $("env-map").value; relight(); });
  $("stops").addEventListener("input", () => { state.stops = Number($("stops").value); redisplay(); });
  $("auto").addEventListener("click", () => {
    state.stops = 0;
    $("stops").value = 0;
    if (gpu) { state.base = 1 / gpu.white(); redisplay(); } else { state.base = null; relight(); }
  });
  $("display").value = state.display;
  $("display").addEventListener("change", () => { state.display = $("display").value; redisplay(); });
}

async function main() {
  meta = await (await fetchOk("field.json")).json();
  $("title").textContent = `${meta.width} × ${meta.height} pixels, ${meta.method}, ${meta.basis}, ${meta.rule} ${meta.value}, ${meta.precision}: ${meta.coefficients} coefficients${meta.lobes.count ? `, ${meta.lobes.count} specular lobes` : ""}`;
  const envs = $("env-map");
  for (const name of meta.env_maps) envs.add(new Option(name, name));
  if (meta.env_maps.length === 0) { $("kind-env").disabled = true; if (state.kind === "env") state.kind = "dir"; }
  else if (!meta.env_maps.includes(state.map)) state.map = meta.env_maps[0];
  envs.value = state.map ?? "";
  zoom = state.zoom ?? Math.max(1, Math.floor(720 / Math.max(meta.width, meta.height)));
  const canvas = $("frame");
  const gl = hash.has("server") ? null : canvas.getContext("webgl2", { preserveDrawingBuffer: true, antialias: false });
  const floats = gl && gl.getExtension("EXT_color_buffer_float");
  if (gl && floats) {
    canvas.width = meta.width * zoom;
    canvas.height = meta.height * zoom;
    const pixels = await download("pixels.bin", "the pixels");
    const coefficients = await download("coefficients.bin", "the coefficients");
    try {
      gpu = new Gpu(gl, meta, pixels, coefficients);
      document.body.dataset.mode = "webgl";
    } catch (e) {
      message(`WebGL2 cannot hold this field (${e.message}): showing frames relit by the server instead, which is slower.`);
    }
  } else {
    message(gl ? "This browser's WebGL2 cannot render to float textures (EXT_color_buffer_float): showing frames relit by the server instead, which is slower."
               : "WebGL2 is not available in this browser: showing frames relit by the server instead, which is slower.");
  }
  if (!gpu) {
    document.body.dataset.mode = "server";
    canvas.style.display = "none";
    const img = $("served");
    img.style.display = "block";
    img.style.width = `${meta.width * zoom}px`;
    img.style.height = `${meta.height * zoom}px`;
  }
  wire();
  showKind();
  drawHemisphere();
  $("stops-value").textContent = state.stops.toFixed(1);
  relight();
}

main().catch((e) => message(String(e)));
