"""A single self-contained HTML page that orbits a point cloud: WebGL, or canvas 2D where
WebGL is unavailable (or the URL ends in ``#2d``). No external script, style or font.

The points are embedded as base64 in a ``<script type="application/octet-stream">``:
``n`` x 3 uint16 little-endian NOCS positions (value / 65535) then ``n`` x 3 uint8
RGB colours. Once drawn, ``<body>`` carries ``data-renderer`` ("webgl" or
"canvas2d") and ``data-points`` (the number drawn), for tests and tooling.
"""

from __future__ import annotations

import base64
import html as _html
import json
from pathlib import Path

import numpy as np

from .points import Cloud

BACKGROUND = "#1b1d22"

_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>__TITLE__</title>
<style>
html, body { margin: 0; height: 100%; overflow: hidden; background: __BG__; color: #d8d8d8;
  font: 13px/1.4 system-ui, sans-serif; }
canvas { display: block; width: 100vw; height: 100vh; touch-action: none; cursor: grab; }
#info { position: absolute; left: 10px; top: 8px; pointer-events: none; text-shadow: 0 0 3px #000; }
#info b { color: #fff; }
</style></head>
<body data-renderer="none" data-points="0">
<canvas id="view"></canvas>
<div id="info"><b>__HEADING__</b><br><span id="stats"></span><br>
drag: orbit · wheel: zoom · c: colour NOCS / RGB · +/-: point size · r: reset</div>
<script id="points" type="application/octet-stream" data-n="__N__">__DATA__</script>
<script>
"use strict";
(function () {
  var META = __META__;
  var el = document.getElementById("points");
  var n = parseInt(el.getAttribute("data-n"), 10);
  var raw = atob(el.textContent.replace(/\\s+/g, ""));
  var bytes = new Uint8Array(raw.length);
  for (var i = 0; i < raw.length; i++) bytes[i] = raw.charCodeAt(i);
  var pos16 = new Uint16Array(bytes.buffer, 0, 3 * n);
  var rgb = bytes.subarray(6 * n, 9 * n);
  var pos = new Float32Array(3 * n);
  for (var k = 0; k < 3 * n; k++) pos[k] = pos16[k] / 65535 - 0.5;   // centred NOCS
  var nocsColour = new Uint8Array(3 * n);
  for (var k = 0; k < 3 * n; k++) nocsColour[k] = Math.round(pos16[k] / 257);
  var YAW0 = Math.PI + 0.6, PITCH0 = 0.45, DIST0 = 1.8;   // front 3/4 from above (ShapeNet v2 front = -z)
  var state = { yaw: YAW0, pitch: PITCH0, dist: DIST0, size: 2, rgbMode: false };
  function reset() { state.yaw = YAW0; state.pitch = PITCH0; state.dist = DIST0; }
  var canvas = document.getElementById("view");
  var force2d = location.hash.indexOf("2d") >= 0;
  var gl = null;
  if (!force2d) {
    try { gl = canvas.getContext("webgl", { antialias: false }) || canvas.getContext("experimental-webgl"); }
    catch (e) { gl = null; }
  }
  var ctx = null;
  if (!gl) {   // a canvas that asked for WebGL may refuse 2D: use a fresh one
    var c2 = document.createElement("canvas");
    c2.id = "view";
    canvas.parentNode.replaceChild(c2, canvas);
    canvas = c2;
    ctx = canvas.getContext("2d");
  }
  function fit() {
    var r = window.devicePixelRatio || 1;
    var w = Math.max(1, Math.floor(canvas.clientWidth * r)), h = Math.max(1, Math.floor(canvas.clientHeight * r));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  }
  // camera: rotate the cloud by yaw about +y, then pitch about +x; perspective from distance dist
  function rotation() {
    var cy = Math.cos(state.yaw), sy = Math.sin(state.yaw), cp = Math.cos(state.pitch), sp = Math.sin(state.pitch);
    // rows of R = Rx(pitch) * Ry(yaw); image y points up
    return [cy, 0, -sy,
            sp * sy, cp, sp * cy,
            cp * sy, -sp, cp * cy];
  }
  var focal = 1 / Math.tan(0.5 * 35 * Math.PI / 180);
  var prog, bufPos, bufCol, bufNocs, locPos, locCol, locMat, locSize, locAspect;
  function initGL() {
    function shader(type, src) {
      var s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    }
    prog = gl.createProgram();
    gl.attachShader(prog, shader(gl.VERTEX_SHADER,
      "attribute vec3 aPos; attribute vec3 aCol; uniform mat3 uR; uniform vec3 uCam; uniform float uSize;" +
      "varying vec3 vCol; void main() { vec3 p = uR * aPos; float d = uCam.x - p.z;" +
      "const float zn = 0.05; const float zf = 20.0;" +   // near / far planes, OpenGL's perspective depth
      "gl_Position = vec4(p.x * uCam.y / uCam.z, p.y * uCam.y, d * (zf + zn) / (zf - zn) - 2.0 * zf * zn / (zf - zn), d);" +
      "gl_PointSize = uSize; vCol = aCol; }"));
    gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
      "precision mediump float; varying vec3 vCol; void main() { gl_FragColor = vec4(vCol, 1.0); }"));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
    locPos = gl.getAttribLocation(prog, "aPos"); locCol = gl.getAttribLocation(prog, "aCol");
    locMat = gl.getUniformLocation(prog, "uR"); locSize = gl.getUniformLocation(prog, "uSize");
    locAspect = gl.getUniformLocation(prog, "uCam");
    bufPos = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, bufPos); gl.bufferData(gl.ARRAY_BUFFER, pos, gl.STATIC_DRAW);
    bufCol = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, bufCol); gl.bufferData(gl.ARRAY_BUFFER, rgb, gl.STATIC_DRAW);
    bufNocs = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, bufNocs); gl.bufferData(gl.ARRAY_BUFFER, nocsColour, gl.STATIC_DRAW);
  }
  function drawGL() {
    fit();
    gl.viewport(0, 0, canvas.width, canvas.height);
    var bg = META.background;
    gl.clearColor(bg[0] / 255, bg[1] / 255, bg[2] / 255, 1);
    gl.enable(gl.DEPTH_TEST);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.useProgram(prog);
    var R = rotation();
    // column-major mat3 for GLSL: pass the transpose of the row-major R
    gl.uniformMatrix3fv(locMat, false, new Float32Array([R[0], R[3], R[6], R[1], R[4], R[7], R[2], R[5], R[8]]));
    gl.uniform3f(locAspect, state.dist, focal, canvas.width / canvas.height);
    gl.uniform1f(locSize, state.size * (window.devicePixelRatio || 1));
    gl.bindBuffer(gl.ARRAY_BUFFER, bufPos);
    gl.enableVertexAttribArray(locPos);
    gl.vertexAttribPointer(locPos, 3, gl.FLOAT, false, 0, 0);
    gl.bindBuffer(gl.ARRAY_BUFFER, state.rgbMode ? bufCol : bufNocs);
    gl.enableVertexAttribArray(locCol);
    gl.vertexAttribPointer(locCol, 3, gl.UNSIGNED_BYTE, true, 0, 0);
    gl.drawArrays(gl.POINTS, 0, n);
  }
  var image = null, zbuf = null;
  function draw2D() {
    fit();
    var w = canvas.width, h = canvas.height;
    if (!image || image.width !== w || image.height !== h) {
      image = ctx.createImageData(w, h); zbuf = new Float32Array(w * h);
    }
    var px = new Uint32Array(image.data.buffer);
    var bg = META.background, le = new Uint8Array(new Uint32Array([1]).buffer)[0] === 1;
    var bgw = le ? (255 << 24 | bg[2] << 16 | bg[1] << 8 | bg[0]) >>> 0 : (bg[0] << 24 | bg[1] << 16 | bg[2] << 8 | 255) >>> 0;
    px.fill(bgw); zbuf.fill(Infinity);
    var R = rotation(), col = state.rgbMode ? rgb : nocsColour;
    var s = Math.max(1, Math.round(state.size * (window.devicePixelRatio || 1))), half = Math.floor(s / 2);
    var f = focal * h / 2, cx = w / 2, cyy = h / 2;
    for (var i = 0; i < n; i++) {
      var x = pos[3 * i], y = pos[3 * i + 1], z = pos[3 * i + 2];
      var X = R[0] * x + R[1] * y + R[2] * z, Y = R[3] * x + R[4] * y + R[5] * z, Z = R[6] * x + R[7] * y + R[8] * z;
      var depth = state.dist - Z;
      if (depth <= 0.05) continue;
      var u = Math.round(cx + f * X / depth) - half, v = Math.round(cyy - f * Y / depth) - half;
      var c = le ? (255 << 24 | col[3 * i + 2] << 16 | col[3 * i + 1] << 8 | col[3 * i]) >>> 0
                 : (col[3 * i] << 24 | col[3 * i + 1] << 16 | col[3 * i + 2] << 8 | 255) >>> 0;
      for (var dv = 0; dv < s; dv++) {
        var vv = v + dv; if (vv < 0 || vv >= h) continue;
        for (var du = 0; du < s; du++) {
          var uu = u + du; if (uu < 0 || uu >= w) continue;
          var p = vv * w + uu;
          if (depth < zbuf[p]) { zbuf[p] = depth; px[p] = c; }
        }
      }
    }
    ctx.putImageData(image, 0, 0);
  }
  var renderer = "canvas2d";
  if (gl) {
    try { initGL(); renderer = "webgl"; }
    catch (e) { console.log("WebGL failed, canvas 2D instead: " + e); gl = null; }
    if (!gl) {
      var c3 = document.createElement("canvas"); c3.id = "view";
      canvas.parentNode.replaceChild(c3, canvas); canvas = c3; ctx = canvas.getContext("2d");
    }
  }
  var pending = false;
  function redraw() {
    if (pending) return;
    pending = true;
    var go = function () { pending = false; if (gl) drawGL(); else draw2D(); };
    if (window.requestAnimationFrame) window.requestAnimationFrame(go); else setTimeout(go, 16);
  }
  function drawNow() { if (gl) drawGL(); else draw2D(); }
  document.getElementById("stats").textContent = n.toLocaleString("en") + " points · " + renderer +
      (META.subsampled ? " · random " + n.toLocaleString("en") + " of " + META.total.toLocaleString("en") : "");
  var drag = null;
  function bind(target) {
    target.addEventListener("pointerdown", function (e) {
      drag = { x: e.clientX, y: e.clientY }; if (target.setPointerCapture) target.setPointerCapture(e.pointerId);
    });
    target.addEventListener("pointermove", function (e) {
      if (!drag) return;
      state.yaw += (e.clientX - drag.x) * 0.01; state.pitch += (e.clientY - drag.y) * 0.01;
      state.pitch = Math.max(-1.55, Math.min(1.55, state.pitch));
      drag = { x: e.clientX, y: e.clientY }; redraw();
    });
    target.addEventListener("pointerup", function () { drag = null; });
    target.addEventListener("wheel", function (e) {
      e.preventDefault(); state.dist = Math.max(0.8, Math.min(8, state.dist * Math.exp(e.deltaY * 0.001))); redraw();
    }, { passive: false });
  }
  bind(canvas);
  window.addEventListener("keydown", function (e) {
    if (e.key === "c") state.rgbMode = !state.rgbMode;
    else if (e.key === "+" || e.key === "=") state.size = Math.min(12, state.size + 1);
    else if (e.key === "-") state.size = Math.max(1, state.size - 1);
    else if (e.key === "r") reset();
    else return;
    redraw();
  });
  window.addEventListener("resize", redraw);
  drawNow();
  document.body.setAttribute("data-renderer", renderer);
  document.body.setAttribute("data-points", String(n));
})();
</script>
</body></html>
"""


def write_html(path: Path, cloud: Cloud, title: str, max_points: int | None = 300_000, seed: int = 0) -> dict:
    """Write the viewer page for ``cloud`` (a seeded random subset of at most ``max_points``).

    Returns {"points": drawn, "total": in the cloud, "bytes": page size}.
    """
    shown = cloud.subsample(max_points, seed)
    q = np.round(np.clip(shown.xyz, 0.0, 1.0) * 65535).astype("<u2")
    payload = q.tobytes() + np.ascontiguousarray(shown.rgb, dtype=np.uint8).tobytes()
    data = base64.b64encode(payload).decode("ascii")
    data = "\n".join(data[i:i + 120] for i in range(0, len(data), 120))
    bg = [int(BACKGROUND[i:i + 2], 16) for i in (1, 3, 5)]
    meta = {"background": bg, "total": len(cloud), "subsampled": len(shown) < len(cloud), "title": title}
    page = (_PAGE.replace("__TITLE__", _html.escape(f"shapenetcoco preview: {title}"))
            .replace("__HEADING__", _html.escape(title))
            .replace("__BG__", BACKGROUND)
            .replace("__META__", json.dumps(meta).replace("</", "<\\/"))
            .replace("__N__", str(len(shown)))
            .replace("__DATA__", data))
    Path(path).write_text(page, encoding="utf-8")
    return {"points": len(shown), "total": len(cloud), "bytes": len(page.encode("utf-8"))}
