// lumitexel viewer: the model's Lafortune SVBRDF, normal map and mip-maps in WebGL2.
// The shading follows lumitexel.render.ModelRenderer (docs/viewer.md): per pixel the
// trilinearly filtered weights and tangent-space normal (the same mip pyramid and
// level), sum_k w_k f_k(u, v) u_z I / d^2; OpenCV pinhole camera with pixel centres at
// integers and cx = (W - 1) / 2; tone mapping srgb(clip(e L, 0, 1)); cast shadows from
// a shadow map (distance to the light) of a perspective frustum from the light fitted to
// the mesh's bounding sphere, where ModelRenderer traces a shadow ray.
"use strict";

(function () {
  const MAX_LEVELS = 16;
  const MAX_CLUSTERS = 64;
  const SHADOW_SIZE = 4096; // at most: the GPU's MAX_TEXTURE_SIZE / MAX_RENDERBUFFER_SIZE
  // the shadow map's frustum holds the bounding sphere while the light is farther than
  // this many radii from the centre; nearer, the page renders no cast shadows
  const SHADOW_MIN_DIST = 1.02;

  // shadow pass: distance from the light per texel (R32F), perspective frustum fitted to
  // the bounding sphere (same projection as the camera's, square, centred)
  const SVS = `#version 300 es
precision highp float;
layout(location = 0) in vec3 a_pos;
uniform vec3 u_light, u_srx, u_sry, u_srz;
uniform vec2 u_sf, u_snf;
out vec3 v_pos;
void main() {
  vec3 d = a_pos - u_light;
  vec3 c = vec3(dot(u_srx, d), dot(u_sry, d), dot(u_srz, d));
  float n = u_snf.x, f = u_snf.y;
  gl_Position = vec4(u_sf.x * c.x, u_sf.y * c.y, (f + n) / (f - n) * c.z - 2.0 * f * n / (f - n), c.z);
  v_pos = a_pos;
}`;
  const SFS = `#version 300 es
precision highp float;
uniform vec3 u_light;
in vec3 v_pos;
out vec4 o_dist;
void main() { o_dist = vec4(length(v_pos - u_light), 0.0, 0.0, 1.0); }`;

  const VS = `#version 300 es
precision highp float;
layout(location = 0) in vec3 a_pos;
layout(location = 1) in vec3 a_nrm;
layout(location = 2) in vec2 a_uv;
layout(location = 3) in vec4 a_tan;
layout(location = 4) in vec3 a_fn;
layout(location = 5) in float a_tpm;
uniform vec3 u_eye, u_rx, u_ry, u_rz;
uniform vec2 u_f, u_c, u_nf;
out vec3 v_pos, v_nrm, v_tan, v_fn;
out vec2 v_uv;
out float v_sign, v_tpm;
void main() {
  vec3 d = a_pos - u_eye;
  vec3 c = vec3(dot(u_rx, d), dot(u_ry, d), dot(u_rz, d));
  float n = u_nf.x, f = u_nf.y;
  gl_Position = vec4(u_f.x * c.x + u_c.x * c.z, -(u_f.y * c.y + u_c.y * c.z),
                     (f + n) / (f - n) * c.z - 2.0 * f * n / (f - n), c.z);
  v_pos = a_pos; v_nrm = a_nrm; v_tan = a_tan.xyz; v_sign = a_tan.w; v_uv = a_uv;
  v_fn = a_fn; v_tpm = a_tpm;
}`;

  const FS = `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2DArray;
uniform highp sampler2DArray u_tex;
uniform highp sampler2D u_params;
uniform int u_channels, u_lobes, u_wlayers, u_nlevels, u_m, u_clusters, u_mode;
uniform bool u_tonemap, u_shadows;
uniform highp sampler2D u_shadow;
uniform vec3 u_srx, u_sry, u_srz;
uniform vec2 u_sf;
uniform float u_stexel;
uniform ivec3 u_levels[${MAX_LEVELS}];
uniform vec3 u_palette[${MAX_CLUSTERS}];
uniform vec3 u_eye, u_light;
uniform float u_intensity, u_focal, u_exposure;
in vec3 v_pos, v_nrm, v_tan, v_fn;
in vec2 v_uv;
in float v_sign, v_tpm;
out vec4 o_color;

// bilinear lookup of one mip level as in render._bilinear_add (clamp to the level)
vec4 bilinear(int layer, int lv, vec2 uv) {
  ivec3 r = u_levels[lv];
  float s = float(r.z);
  float x = uv.x * s - 0.5, y = uv.y * s - 0.5;
  float x0 = floor(x), y0 = floor(y);
  float fx = x - x0, fy = y - y0;
  vec4 acc = vec4(0.0);
  for (int dy = 0; dy < 2; dy++) {
    int yy = clamp(int(y0) + dy, 0, r.z - 1);
    float wy = dy == 1 ? fy : 1.0 - fy;
    for (int dx = 0; dx < 2; dx++) {
      int xx = clamp(int(x0) + dx, 0, r.z - 1);
      float w = wy * (dx == 1 ? fx : 1.0 - fx);
      acc += w * texelFetch(u_tex, ivec3(r.x + xx, r.y + yy, layer), 0);
    }
  }
  return acc;
}

int g_l0, g_l1;
float g_fr;
vec4 trilinear(int layer, vec2 uv) {
  vec4 a = (1.0 - g_fr) * bilinear(layer, g_l0, uv);
  if (g_fr > 0.0) a += g_fr * bilinear(layer, g_l1, uv);
  return a;
}

vec3 lafortune(int k, float uz, float vz, float uvd) {
  vec3 f = texelFetch(u_params, ivec2(0, k), 0).rgb;
  float dxy = uvd - uz * vz, zz = uz * vz;
  for (int i = 0; i < u_lobes; i++) {
    vec3 cx = texelFetch(u_params, ivec2(1 + 3 * i, k), 0).rgb;
    vec3 cz = texelFetch(u_params, ivec2(2 + 3 * i, k), 0).rgb;
    vec3 n = texelFetch(u_params, ivec2(3 + 3 * i, k), 0).rgb;
    vec3 b = cx * dxy + cz * zz;
    vec3 val = exp(min(n * log(max(b, vec3(1e-30))), vec3(88.0)));
    f += mix(vec3(0.0), val, greaterThan(b, vec3(0.0)));
  }
  return f;
}

// the shadow ray of ModelRenderer: blocked when the shadow map holds a surface nearer to
// the light than the point, offset along the mesh normal by sin(N, l) shadow texels and
// compared with a 1-texel margin (a texel: the map's footprint at the point's distance);
// the offsets were chosen on the studio torus and bust (benchmarks/viewer_fps.py)
bool shadowed(vec3 p, vec3 N) {
  if (!u_shadows) return false;
  float texel = u_stexel * length(p - u_light);
  float cl = dot(N, normalize(u_light - p));
  vec3 q = p + sqrt(max(1.0 - cl * cl, 0.0)) * texel * N;
  vec3 d = q - u_light;
  vec3 c = vec3(dot(u_srx, d), dot(u_sry, d), dot(u_srz, d));
  if (c.z <= 0.0) return false;
  vec2 uv = 0.5 + 0.5 * u_sf * c.xy / c.z;
  if (any(lessThan(uv, vec2(0.0))) || any(greaterThan(uv, vec2(1.0)))) return false;
  int size = textureSize(u_shadow, 0).x;
  ivec2 ij = clamp(ivec2(floor(uv * float(size))), ivec2(0), ivec2(size - 1));
  float stored = texelFetch(u_shadow, ij, 0).r;
  return stored < length(d) - texel;
}

vec3 srgb(vec3 x) {
  x = clamp(x, 0.0, 1.0);
  return mix(1.055 * pow(x, vec3(1.0 / 2.4)) - 0.055, 12.92 * x,
             lessThanEqual(x, vec3(0.0031308)));
}

void main() {
  vec3 p = v_pos;
  vec3 ray = p - u_eye;
  float t = length(ray);
  vec3 dir = ray / t;
  vec3 fn = normalize(v_fn);
  float cosr = abs(dot(fn, dir));
  float foot = t / u_focal / sqrt(max(cosr, 0.1));
  float level = log2(max(foot * v_tpm, 1.0));
  float lv = clamp(level, 0.0, float(u_nlevels - 1));
  g_l0 = int(floor(lv));
  g_fr = lv - float(g_l0);
  g_l1 = min(g_l0 + 1, u_nlevels - 1);

  vec3 N = normalize(v_nrm);
  vec3 T = v_tan - N * dot(v_tan, N);
  if (length(T) < 1e-6) T = abs(N.x) < 0.9 ? cross(N, vec3(1, 0, 0)) : cross(N, vec3(0, 1, 0));
  T = normalize(T);
  vec3 B = v_sign * cross(N, T);
  vec3 tn = trilinear(u_wlayers, v_uv).xyz;
  vec3 n = tn.x * T + tn.y * B + tn.z * N;
  float nn = length(n);
  n = nn > 0.0 ? n / nn : N;

  vec3 tl = u_light - p;
  float dist = length(tl);
  vec3 l = tl / dist;
  vec3 v = -dir;
  float uz = dot(l, n), vz = dot(v, n), uvd = dot(l, v);
  // the CPU renderer's shadow ray leaves the geometric surface: blocked where the mesh
  // normal faces away from the light, or by another part of the mesh (the shadow map)
  bool lit = dot(N, l) > 0.0 && !shadowed(p, N);

  vec3 col = vec3(0.0);
  if (u_mode == 0) {
    if (lit && uz > 0.0 && vz > 0.0) {
      for (int j = 0; j < u_wlayers; j++) {
        vec4 w = trilinear(j, v_uv);
        for (int i = 0; i < 4; i++) {
          int k = 4 * j + i;
          if (k >= u_channels) break;
          if (w[i] > 1e-12) col += w[i] * lafortune(k, uz, vz, uvd) * uz;
        }
      }
    }
    col *= u_intensity / (dist * dist);
    if (u_tonemap) col = srgb(col * u_exposure);
  } else {
    // the cluster with the largest weight sum (as the CPU renderer's cluster AOV)
    float csum[${MAX_CLUSTERS}];
    for (int c = 0; c < u_clusters; c++) csum[c] = 0.0;
    for (int j = 0; j < u_wlayers; j++) {
      vec4 w = trilinear(j, v_uv);
      for (int i = 0; i < 4; i++) {
        int k = 4 * j + i;
        if (k < u_channels) csum[k / u_m] += w[i];
      }
    }
    int best = 0;
    for (int c = 1; c < u_clusters; c++) if (csum[c] > csum[best]) best = c;
    if (u_mode == 1) col = u_palette[best];
    else if (u_mode == 2) col = 0.5 * n + 0.5;
    else if (u_mode == 4) col = 0.5 * N + 0.5;
    else {
      col = vec3(0.0);
      for (int i = 0; i < 3 && i < u_m; i++) {
        int k = best * u_m + i;
        col[i] = trilinear(k / 4, v_uv)[k % 4];
      }
    }
  }
  o_color = vec4(col, 1.0);
}`;

  // ---------------------------------------------------------------- vectors
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
  const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
    a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => Math.sqrt(dot(a, a));
  const unit = (a) => scale(a, 1 / norm(a));

  // studio.look_at: OpenCV rotation rows (x right, y down, z forward), up = +z
  function lookAt(eye, target) {
    const z = unit(sub(target, eye));
    let x = cross(z, [0, 0, 1]);
    if (norm(x) < 1e-9) x = cross(z, [1, 0, 0]);
    x = unit(x);
    return [x, cross(z, x), z];
  }

  // ---------------------------------------------------------------- URL fragment
  const NAMES3 = ["eye", "target", "light"];
  function parseFragment(hash) {
    const out = {};
    const q = new URLSearchParams(hash.replace(/^#/, ""));
    for (const [key, value] of q) {
      const nums = value.split(",").map(Number);
      if (nums.some((x) => !Number.isFinite(x))) continue;
      if (NAMES3.includes(key) && nums.length === 3) out[key] = nums;
      else if (key === "resolution" && nums.length === 2 && nums.every((x) => x >= 1)) {
        out.resolution = nums.map(Math.round);
      } else if (["intensity", "fov", "exposure"].includes(key) && nums.length === 1 &&
                 nums[0] > 0) {
        out[key] = nums[0];
      } else if (key === "ui" && nums.length === 1) out.ui = nums[0] !== 0;
      else if (key === "aov" && nums.length === 1) out.aov = nums[0];
      else if (key === "shadows" && nums.length === 1) out.shadows = nums[0] !== 0;
    }
    return out;
  }

  const fmt = (x) => String(Number(x.toPrecision(7)));
  function fragmentOf(s) {
    const parts = [`eye=${s.eye.map(fmt)}`, `target=${s.target.map(fmt)}`,
      `light=${(s.atCamera ? s.eye : s.light).map(fmt)}`, `intensity=${fmt(s.intensity)}`];
    if (s.fixedResolution) parts.push(`resolution=${s.resolution.join(",")}`);
    parts.push(`fov=${fmt(s.fov)}`);
    if (s.exposure !== null) parts.push(`exposure=${fmt(s.exposure)}`);
    if (!s.ui) parts.push("ui=0");
    if (s.aov) parts.push(`aov=${s.aov}`);
    if (!s.shadows) parts.push("shadows=0");
    return parts.join("&");
  }

  // ---------------------------------------------------------------- data loading
  function loadScript(src) {
    return new Promise((resolve, reject) => {
      const el = document.createElement("script");
      el.src = src;
      el.onload = () => { el.remove(); resolve(); };
      el.onerror = () => { el.remove(); reject(new Error(`cannot load ${src}`)); };
      document.head.appendChild(el);
    });
  }

  const pending = {};
  window.lumitexelBlob = function (name, b64) {
    const bin = atob(b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    pending[name] = bytes.buffer;
  };

  async function loadData() {
    let manifest = null;
    if (location.protocol !== "file:") {
      try {
        const r = await fetch("data/manifest.json");
        if (r.ok) manifest = await r.json();
      } catch (e) { manifest = null; }
    }
    if (!manifest) {
      await loadScript("data/manifest.js");
      manifest = window.LUMITEXEL_MANIFEST;
    }
    if (!manifest || manifest.format !== "lumitexel-viewer") {
      throw new Error("no model data (data/manifest.json or data/manifest.js)");
    }
    const blobs = {};
    for (const name of Object.keys(manifest.blobs)) {
      if (manifest.blob_format === "js") {
        await loadScript(`data/${name}.js`);
        blobs[name] = new Float32Array(pending[name]);
        delete pending[name];
      } else {
        const r = await fetch(`data/${name}.bin`);
        if (!r.ok) throw new Error(`data/${name}.bin: HTTP ${r.status}`);
        blobs[name] = new Float32Array(await r.arrayBuffer());
      }
      const want = manifest.blobs[name].bytes / 4;
      if (blobs[name].length !== want) throw new Error(`${name}: ${blobs[name].length} floats`);
    }
    return { manifest, blobs };
  }

  // ---------------------------------------------------------------- GL
  function compile(gl, type, src) {
    const sh = gl.createShader(type);
    gl.shaderSource(sh, src);
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) {
      throw new Error("shader: " + gl.getShaderInfoLog(sh));
    }
    return sh;
  }

  function setup(canvas, data) {
    const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true,
      premultipliedAlpha: false, alpha: false });
    if (!gl) throw new Error("this browser has no WebGL2");
    gl.getExtension("EXT_color_buffer_float"); // linear read-back and auto exposure
    const m = data.manifest;
    const prog = gl.createProgram();
    gl.attachShader(prog, compile(gl, gl.VERTEX_SHADER, VS));
    gl.attachShader(prog, compile(gl, gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) {
      throw new Error("program: " + gl.getProgramInfoLog(prog));
    }
    gl.useProgram(prog);
    const U = {};
    const n = gl.getProgramParameter(prog, gl.ACTIVE_UNIFORMS);
    for (let i = 0; i < n; i++) {
      const name = gl.getActiveUniform(prog, i).name.replace(/\[0\]$/, "");
      U[name] = gl.getUniformLocation(prog, name);
    }
    // mesh: one vertex per face corner
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    const buf = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.bufferData(gl.ARRAY_BUFFER, data.blobs.mesh, gl.STATIC_DRAW);
    const stride = 4 * m.corner_floats;
    const attrs = [[0, 3, 0], [1, 3, 3], [2, 2, 6], [3, 4, 8], [4, 3, 12], [5, 1, 15]];
    for (const [loc, size, off] of attrs) {
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, size, gl.FLOAT, false, stride, 4 * off);
    }
    // textures: weight layers + normal layer, each the mip atlas
    const tex = gl.createTexture();
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D_ARRAY, tex);
    gl.texStorage3D(gl.TEXTURE_2D_ARRAY, 1, gl.RGBA32F, m.atlas.width, m.atlas.height, m.layers);
    for (let j = 0; j < m.layers; j++) {
      gl.texSubImage3D(gl.TEXTURE_2D_ARRAY, 0, 0, 0, j, m.atlas.width, m.atlas.height, 1,
        gl.RGBA, gl.FLOAT, data.blobs[`layer${j}`]);
    }
    for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) {
      gl.texParameteri(gl.TEXTURE_2D_ARRAY, p, gl.NEAREST);
    }
    // basis BRDF parameters: texel (i, k) = parameter i of channel k, RGB
    const width = 1 + 3 * m.lobes;
    const par = new Float32Array(4 * width * m.channels);
    m.params.forEach((rows, k) => rows.forEach((row, c) => row.forEach((x, i) => {
      par[4 * (k * width + i) + c] = x;
    })));
    const ptex = gl.createTexture();
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_2D, ptex);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, width, m.channels, 0, gl.RGBA, gl.FLOAT, par);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);

    gl.uniform1i(U.u_tex, 0);
    gl.uniform1i(U.u_params, 1);
    gl.uniform1i(U.u_channels, m.channels);
    gl.uniform1i(U.u_lobes, m.lobes);
    gl.uniform1i(U.u_wlayers, m.layers - 1);
    const levels = m.atlas.levels.slice(0, MAX_LEVELS);
    gl.uniform1i(U.u_nlevels, levels.length);
    gl.uniform3iv(U.u_levels, new Int32Array(levels.flat()));
    gl.uniform1i(U.u_m, m.basis_size);
    gl.uniform1i(U.u_clusters, Math.min(m.clusters, MAX_CLUSTERS));
    gl.uniform3fv(U.u_palette, new Float32Array(m.palette.slice(0, MAX_CLUSTERS).flat()));
    gl.enable(gl.DEPTH_TEST);
    gl.disable(gl.CULL_FACE);

    // shadow map: program, R32F target (distance to the light) + depth, on unit 3
    const sprog = gl.createProgram();
    gl.attachShader(sprog, compile(gl, gl.VERTEX_SHADER, SVS));
    gl.attachShader(sprog, compile(gl, gl.FRAGMENT_SHADER, SFS));
    gl.linkProgram(sprog);
    if (!gl.getProgramParameter(sprog, gl.LINK_STATUS)) {
      throw new Error("shadow program: " + gl.getProgramInfoLog(sprog));
    }
    const SU = {};
    for (const name of ["u_light", "u_srx", "u_sry", "u_srz", "u_sf", "u_snf"]) {
      SU[name] = gl.getUniformLocation(sprog, name);
    }
    let shadow = null;
    const ssize = Math.min(SHADOW_SIZE, gl.getParameter(gl.MAX_TEXTURE_SIZE),
      gl.getParameter(gl.MAX_RENDERBUFFER_SIZE));
    if (gl.getExtension("EXT_color_buffer_float")) {
      const stex = gl.createTexture();
      gl.activeTexture(gl.TEXTURE3);
      gl.bindTexture(gl.TEXTURE_2D, stex);
      gl.texStorage2D(gl.TEXTURE_2D, 1, gl.R32F, ssize, ssize);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      const srb = gl.createRenderbuffer();
      gl.bindRenderbuffer(gl.RENDERBUFFER, srb);
      gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, ssize, ssize);
      const sfbo = gl.createFramebuffer();
      gl.bindFramebuffer(gl.FRAMEBUFFER, sfbo);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, stex, 0);
      gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, srb);
      if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) === gl.FRAMEBUFFER_COMPLETE) {
        shadow = { fbo: sfbo, key: null, size: ssize };
      }
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    }
    gl.useProgram(prog);
    gl.uniform1i(U.u_shadow, 3);
    return { gl, U, prog, sprog, SU, shadow, count: m.corners };
  }

  // the light's frustum: looking at the bounding sphere's centre, the half angles of the
  // bounding box's corners (at most the sphere's, asin(R / d)), +1 %; null when the light
  // is inside the sphere
  function lightFrustum(light, s, size) {
    const dist = norm(sub(s.centre, light));
    if (!(dist > SHADOW_MIN_DIST * s.radius)) return null;
    const [rx, ry, rz] = lookAt(light, s.centre);
    const tsph = s.radius / Math.sqrt(dist * dist - s.radius * s.radius);
    let tx = 0, ty = 0, near = Infinity, far = 0;
    const [lo, hi] = s.bounds;
    for (let i = 0; i < 8; i++) {
      const d = sub([(i & 1 ? hi : lo)[0], (i & 2 ? hi : lo)[1], (i & 4 ? hi : lo)[2]], light);
      const cz = dot(rz, d);
      if (!(cz > 1e-6 * dist)) { tx = ty = tsph; near = 0; break; }
      tx = Math.max(tx, Math.abs(dot(rx, d)) / cz);
      ty = Math.max(ty, Math.abs(dot(ry, d)) / cz);
      near = Math.min(near, cz);
      far = Math.max(far, cz);
    }
    tx = 1.01 * Math.min(tx, tsph);
    ty = 1.01 * Math.min(ty, tsph);
    near = Math.max(Math.min(near, dist - s.radius) * 0.99, 1e-4 * dist);
    far = Math.min(far, dist + s.radius) * 1.01;
    return { rx, ry, rz, f: [1 / tx, 1 / ty], near, far,
      texel: 2 * Math.max(tx, ty) / size };
  }

  // (re)render the shadow map for the current light; returns the frustum or null
  function updateShadow(ctx, s, light) {
    const { gl, SU, shadow } = ctx;
    if (!shadow || !s.shadows) return null;
    const fr = lightFrustum(light, s, shadow.size);
    if (!fr) return null;
    const key = light.join(",") + fr.f.join(",");
    if (shadow.key !== key) {
      gl.useProgram(ctx.sprog);
      gl.bindFramebuffer(gl.FRAMEBUFFER, shadow.fbo);
      gl.viewport(0, 0, shadow.size, shadow.size);
      gl.clearColor(1e30, 0, 0, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.uniform3fv(SU.u_light, light);
      gl.uniform3fv(SU.u_srx, fr.rx);
      gl.uniform3fv(SU.u_sry, fr.ry);
      gl.uniform3fv(SU.u_srz, fr.rz);
      gl.uniform2fv(SU.u_sf, fr.f);
      gl.uniform2f(SU.u_snf, fr.near, fr.far);
      gl.drawArrays(gl.TRIANGLES, 0, ctx.count);
      gl.useProgram(ctx.prog);
      shadow.key = key;
    }
    return fr;
  }

  function draw(ctx, s, tonemap, fbo) {
    const { gl, U } = ctx;
    const [w, h] = s.resolution;
    const light = s.atCamera ? s.eye : s.light;
    const fr = updateShadow(ctx, s, light);
    gl.uniform1i(U.u_shadows, fr ? 1 : 0);
    if (fr) {
      gl.uniform3fv(U.u_srx, fr.rx);
      gl.uniform3fv(U.u_sry, fr.ry);
      gl.uniform3fv(U.u_srz, fr.rz);
      gl.uniform2fv(U.u_sf, fr.f);
      gl.uniform1f(U.u_stexel, fr.texel);
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo || null);
    gl.viewport(0, 0, w, h);
    gl.clearColor(0, 0, 0, fbo ? 0 : 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    const f = 0.5 * w / Math.tan(s.fov * Math.PI / 360);
    const cx = (w - 1) / 2, cy = (h - 1) / 2;
    const [rx, ry, rz] = lookAt(s.eye, s.target);
    const dist = norm(sub(s.eye, s.centre));
    const near = Math.max(dist - 2 * s.radius, 1e-4 * dist);
    const far = dist + 2 * s.radius;
    gl.uniform3fv(U.u_eye, s.eye);
    gl.uniform3fv(U.u_rx, rx);
    gl.uniform3fv(U.u_ry, ry);
    gl.uniform3fv(U.u_rz, rz);
    gl.uniform2f(U.u_f, 2 * f / w, 2 * f / h);
    gl.uniform2f(U.u_c, (2 * cx + 1 - w) / w, (2 * cy + 1 - h) / h);
    gl.uniform2f(U.u_nf, near, far);
    gl.uniform1f(U.u_focal, f);
    gl.uniform3fv(U.u_light, light);
    gl.uniform1f(U.u_intensity, s.intensity);
    gl.uniform1f(U.u_exposure, s.exposure === null ? 1 : s.exposure);
    gl.uniform1i(U.u_tonemap, tonemap ? 1 : 0);
    gl.uniform1i(U.u_mode, tonemap ? s.aov : 0);
    gl.drawArrays(gl.TRIANGLES, 0, ctx.count);
  }

  // linear radiance (RGBA float32, rows top to bottom; alpha 1 on the object)
  function renderLinear(ctx, s) {
    const { gl } = ctx;
    const [w, h] = s.resolution;
    const fbo = gl.createFramebuffer();
    const ct = gl.createTexture();
    gl.activeTexture(gl.TEXTURE2); // units 0 and 1 hold the model
    gl.bindTexture(gl.TEXTURE_2D, ct);
    gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32F, w, h);
    const rb = gl.createRenderbuffer();
    gl.bindRenderbuffer(gl.RENDERBUFFER, rb);
    gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, w, h);
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, ct, 0);
    gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, rb);
    if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE) {
      throw new Error("no float framebuffer (EXT_color_buffer_float)");
    }
    draw(ctx, s, false, fbo);
    const px = new Float32Array(4 * w * h);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.FLOAT, px);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.deleteFramebuffer(fbo);
    gl.deleteTexture(ct);
    gl.deleteRenderbuffer(rb);
    const out = new Float32Array(4 * w * h);
    for (let y = 0; y < h; y++) {
      out.set(px.subarray(4 * w * (h - 1 - y), 4 * w * (h - y)), 4 * w * y);
    }
    return out;
  }

  // report.auto_exposure: the 99th percentile of the object's brightest channel -> 0.9
  function autoExposure(px) {
    const peaks = [];
    for (let i = 0; i < px.length; i += 4) {
      const p = Math.max(px[i], px[i + 1], px[i + 2]);
      if (p > 0) peaks.push(p);
    }
    if (!peaks.length) return 1;
    peaks.sort((a, b) => a - b);
    const pos = 0.99 * (peaks.length - 1);
    const i = Math.floor(pos);
    const q = peaks[i] + (pos - i) * ((peaks[Math.min(i + 1, peaks.length - 1)]) - peaks[i]);
    return 0.9 / q;
  }

  function toBase64(f32) {
    const bytes = new Uint8Array(f32.buffer);
    let s = "";
    for (let i = 0; i < bytes.length; i += 0x8000) {
      s += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
    }
    return btoa(s);
  }

  // ---------------------------------------------------------------- page
  async function main() {
    const status = document.getElementById("status");
    const canvas = document.getElementById("view");
    const data = await loadData();
    const m = data.manifest;
    if (m.title) document.getElementById("title").textContent = m.title;
    const frag = parseFragment(location.hash);
    const s = {
      centre: m.centre, radius: m.radius, bounds: m.bounds, ui: frag.ui !== false, aov: frag.aov || 0,
      shadows: frag.shadows !== false,
      target: frag.target || m.centre.slice(), fov: frag.fov || 40,
      exposure: frag.exposure || null, fixedResolution: !!frag.resolution,
      resolution: frag.resolution || [window.innerWidth, window.innerHeight],
    };
    s.eye = frag.eye || add(s.target, scale(unit([3, 1.2, 1.1]), 3 * m.radius));
    s.atCamera = !frag.light;
    s.light = frag.light || s.eye.slice();
    s.intensity = frag.intensity ||
      (frag.light ? 10 : dot(sub(s.light, s.target), sub(s.light, s.target)));
    document.body.classList.toggle("noui", !s.ui);
    const ctx = setup(canvas, data);

    function resize() {
      if (!s.fixedResolution) s.resolution = [window.innerWidth, window.innerHeight];
      canvas.width = s.resolution[0];
      canvas.height = s.resolution[1];
      canvas.style.width = `${s.resolution[0]}px`;
      canvas.style.height = `${s.resolution[1]}px`;
    }
    resize();
    if (s.exposure === null) s.exposure = autoExposure(renderLinear(ctx, s));

    const el = (id) => document.getElementById(id);
    function syncUi() {
      el("exposure").value = Math.log2(s.exposure);
      el("exposure-value").textContent = s.exposure.toPrecision(3);
      el("intensity").value = Math.log2(s.intensity);
      el("intensity-value").textContent = s.intensity.toPrecision(3);
      el("at-camera").checked = s.atCamera;
      el("shadows").checked = s.shadows;
      el("aov").value = String(s.aov);
    }
    let queued = false;
    function redraw() {
      if (queued) return;
      queued = true;
      requestAnimationFrame(() => {
        queued = false;
        draw(ctx, s, true, null);
        history.replaceState(null, "", "#" + fragmentOf(s));
      });
    }
    function changed() { syncUi(); redraw(); }

    el("exposure").addEventListener("input", (e) => { s.exposure = 2 ** +e.target.value; changed(); });
    el("intensity").addEventListener("input", (e) => { s.intensity = 2 ** +e.target.value; changed(); });
    el("at-camera").addEventListener("change", (e) => {
      s.atCamera = e.target.checked;
      if (!s.atCamera) s.light = s.eye.slice();
      changed();
    });
    el("aov").addEventListener("change", (e) => { s.aov = +e.target.value; changed(); });
    el("shadows").addEventListener("change", (e) => { s.shadows = e.target.checked; changed(); });
    el("auto").addEventListener("click", () => {
      s.exposure = autoExposure(renderLinear(ctx, s));
      changed();
    });
    window.addEventListener("resize", () => { resize(); redraw(); });
    window.addEventListener("hashchange", () => {
      const f = parseFragment(location.hash);
      for (const k of ["eye", "target", "intensity", "fov", "exposure", "aov"]) {
        if (f[k] !== undefined) s[k] = f[k];
      }
      if (f.light) { s.light = f.light; s.atCamera = false; }
      if (f.resolution) { s.resolution = f.resolution; s.fixedResolution = true; resize(); }
      if (f.shadows !== undefined) s.shadows = f.shadows;
      if (f.ui !== undefined) { s.ui = f.ui; document.body.classList.toggle("noui", !s.ui); }
      changed();
    });

    // orbit a point around the target (z up)
    function orbit(p, dx, dy) {
      const d = sub(p, s.target);
      const r = norm(d);
      let az = Math.atan2(d[1], d[0]) - dx * 0.01;
      let el2 = Math.asin(Math.max(-1, Math.min(1, d[2] / r))) + dy * 0.01;
      el2 = Math.max(-1.55, Math.min(1.55, el2));
      return add(s.target, scale([Math.cos(el2) * Math.cos(az), Math.cos(el2) * Math.sin(az),
        Math.sin(el2)], r));
    }
    let drag = null;
    canvas.addEventListener("pointerdown", (e) => {
      drag = { x: e.clientX, y: e.clientY, light: e.shiftKey };
      canvas.setPointerCapture(e.pointerId);
    });
    canvas.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      drag.x = e.clientX;
      drag.y = e.clientY;
      if (drag.light) {
        if (s.atCamera) { s.atCamera = false; s.light = s.eye.slice(); }
        s.light = orbit(s.light, dx, dy);
      } else {
        s.eye = orbit(s.eye, dx, dy);
      }
      changed();
    });
    canvas.addEventListener("pointerup", () => { drag = null; });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      const d = sub(s.eye, s.target);
      s.eye = add(s.target, scale(d, Math.exp(e.deltaY * 0.001)));
      changed();
    }, { passive: false });

    syncUi();
    draw(ctx, s, true, null);
    history.replaceState(null, "", "#" + fragmentOf(s));
    status.textContent = "";
    window.lumitexel.state = s;
    window.lumitexel.renderLinear = () => toBase64(renderLinear(ctx, s));
    window.lumitexel.draw = () => draw(ctx, s, true, null);
  }

  window.lumitexel = { ready: false, error: null };
  main().then(() => { window.lumitexel.ready = true; }, (err) => {
    window.lumitexel.error = String(err && err.message || err);
    document.getElementById("status").textContent = "lumitexel viewer: " + window.lumitexel.error;
    document.body.classList.remove("noui");
  });
})();
