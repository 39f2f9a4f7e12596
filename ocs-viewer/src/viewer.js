// ocs-viewer: the drawing and control code of a replay page. It reads the JSON in #ocs-data
// (format "ocs-replay/1", described in the ocs-viewer crate docs) and draws with canvas 2D:
// flat-shaded polygons, back faces culled, sorted far to near (painter's algorithm).
(function () {
  'use strict';
  var statusEl = document.getElementById('ocs-status');
  var failed = false;
  function fail(msg) {
    failed = true;
    statusEl.textContent = 'error: ' + msg;
    statusEl.dataset.state = 'error';
  }
  window.addEventListener('error', function (e) {
    fail((e.message || 'script error') + (e.lineno ? ' (line ' + e.lineno + ')' : ''));
  });
  try {
    main();
  } catch (e) {
    fail(e && e.stack ? e.stack : String(e));
  }

  function main() {
    var D = JSON.parse(document.getElementById('ocs-data').textContent);
    if (D.format !== 'ocs-replay/1') throw new Error('unknown data format ' + D.format);
    var U = D.units, F = D.frames, N = F.count, RB = D.robot;
    if (!(N >= 1)) throw new Error('the replay has no frames');

    // ---- data -------------------------------------------------------------------------------
    function scaled(a, s) {
      var o = new Float64Array(a.length);
      for (var i = 0; i < a.length; i++) o[i] = a[i] * s;
      return o;
    }
    var T = scaled(F.t, U.time);
    var BASE = new Float64Array(6 * N);
    for (var i = 0; i < 6 * N; i++) BASE[i] = F.base[i] * (i % 6 < 3 ? U.length : U.angle);
    var Q = scaled(F.q, U.angle), FORCE = scaled(F.force, U.force), COM = scaled(F.com, U.length);
    var MODE = F.mode;
    var PUSH = {};
    for (i = 0; i + 3 < F.push.length; i += 4) {
      PUSH[F.push[i]] = [F.push[i + 1] * U.force, F.push[i + 2] * U.force, F.push[i + 3] * U.force];
    }
    var PLANS = D.plans.map(function (p) { return { t: p.t * U.time, com: scaled(p.com, U.length) }; });
    var t0 = T[0], t1 = T[N - 1];
    var weight = RB.mass * 9.81;
    var FORCE_SCALE = 1.2 / weight; // metres of arrow per newton: the weight is 1.2 m
    var LEG_NAMES = RB.legs.map(function (l) { return l.name.toUpperCase(); });

    // ---- small vector algebra (arrays of 3, row-major 3x3) -------------------------------------
    function add(a, b) { return [a[0] + b[0], a[1] + b[1], a[2] + b[2]]; }
    function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
    function mul(a, s) { return [a[0] * s, a[1] * s, a[2] * s]; }
    function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
    function cross(a, b) {
      return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    }
    function norm(a) { return Math.sqrt(dot(a, a)); }
    function unit(a) { var n = norm(a); return n > 0 ? mul(a, 1 / n) : [0, 0, 1]; }
    function mv(m, v) {
      return [m[0] * v[0] + m[1] * v[1] + m[2] * v[2], m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
        m[6] * v[0] + m[7] * v[1] + m[8] * v[2]];
    }
    function mm(a, b) {
      var o = new Array(9);
      for (var r = 0; r < 3; r++) {
        for (var c = 0; c < 3; c++) {
          o[3 * r + c] = a[3 * r] * b[c] + a[3 * r + 1] * b[3 + c] + a[3 * r + 2] * b[6 + c];
        }
      }
      return o;
    }
    // R(θ) = Rz(yaw) Ry(pitch) Rx(roll), base to world.
    function rotZYX(yaw, pitch, roll) {
      var cz = Math.cos(yaw), sz = Math.sin(yaw), cy = Math.cos(pitch), sy = Math.sin(pitch);
      var cx = Math.cos(roll), sx = Math.sin(roll);
      return [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
        sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
        -sy, cy * sx, cy * cx];
    }
    // Rotation by angle q about the unit axis a (Rodrigues).
    function axisAngle(a, q) {
      var c = Math.cos(q), s = Math.sin(q), C = 1 - c, x = a[0], y = a[1], z = a[2];
      return [c + x * x * C, x * y * C - z * s, x * z * C + y * s,
        y * x * C + z * s, c + y * y * C, y * z * C - x * s,
        z * x * C - y * s, z * y * C + x * s, c + z * z * C];
    }

    // ---- the robot at a time -----------------------------------------------------------------
    function frameAt(t) {
      if (!(t > T[0])) return [0, 0];
      if (t >= T[N - 1]) return [N - 1, 0];
      var lo = 0, hi = N - 1;
      while (hi - lo > 1) {
        var m = (lo + hi) >> 1;
        if (T[m] <= t) lo = m; else hi = m;
      }
      return [lo, (t - T[lo]) / (T[lo + 1] - T[lo])];
    }
    function lerpRow(arr, w, k, a) {
      var o = new Array(w), k1 = Math.min(k + 1, N - 1);
      for (var j = 0; j < w; j++) o[j] = arr[k * w + j] + a * (arr[k1 * w + j] - arr[k * w + j]);
      return o;
    }
    // Joint and foot positions (world) by the chain T_k = T_{k-1} (R_k, p_k) Rot(a_k, q_k).
    function pose(t) {
      var f = frameAt(t), k = f[0], a = f[1];
      var b = lerpRow(BASE, 6, k, a), q = lerpRow(Q, 12, k, a);
      var Rb = rotZYX(b[3], b[4], b[5]), pb = [b[0], b[1], b[2]];
      var legs = RB.legs.map(function (leg, l) {
        var R = Rb, p = pb, pts = [];
        for (var j = 0; j < 3; j++) {
          var J = leg.joints[j];
          p = add(p, mv(R, J.pos));
          R = mm(R, J.rot);
          pts.push(p);
          R = mm(R, axisAngle(J.axis, q[3 * l + j]));
        }
        pts.push(add(p, mv(R, leg.foot)));
        return pts;
      });
      return {
        t: t, k: k, Rb: Rb, pb: pb, legs: legs, force: lerpRow(FORCE, 12, k, a),
        com: lerpRow(COM, 3, k, a), mode: MODE[k], push: PUSH[k] || null
      };
    }
    function planAt(t) {
      var best = -1;
      var lo = 0, hi = PLANS.length - 1;
      while (lo <= hi) {
        var m = (lo + hi) >> 1;
        if (PLANS[m].t <= t + 1e-9) { best = m; lo = m + 1; } else hi = m - 1;
      }
      return best;
    }

    // ---- camera and projection ---------------------------------------------------------------
    var DEFAULT_CAM = { az: -1.1, el: 0.27, dist: 3.0 };
    var cam = { az: DEFAULT_CAM.az, el: DEFAULT_CAM.el, dist: DEFAULT_CAM.dist, target: [0, 0, 0.3] };
    var FOV = 40 * Math.PI / 180, NEAR = 0.05;
    var LIGHT = unit([0.3, -0.55, 1.0]);
    var eye, fwd, right, up, focal, cx, cy;
    function setupView(w, h) {
      var ce = Math.cos(cam.el);
      eye = add(cam.target, mul([ce * Math.cos(cam.az), ce * Math.sin(cam.az), Math.sin(cam.el)], cam.dist));
      fwd = unit(sub(cam.target, eye));
      right = unit(cross(fwd, [0, 0, 1]));
      up = cross(right, fwd);
      focal = 0.5 * h / Math.tan(FOV / 2);
      cx = w / 2;
      cy = h * 0.46;
    }
    function toCam(p) { var d = sub(p, eye); return [dot(d, right), dot(d, up), dot(d, fwd)]; }
    function proj(c) { return [cx + focal * c[0] / c[2], cy - focal * c[1] / c[2]]; }
    function clipPoly(cs) {
      var out = [];
      for (var i = 0; i < cs.length; i++) {
        var a = cs[i], b = cs[(i + 1) % cs.length], ina = a[2] >= NEAR, inb = b[2] >= NEAR;
        if (ina) out.push(a);
        if (ina !== inb) {
          var s = (NEAR - a[2]) / (b[2] - a[2]);
          out.push([a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), NEAR]);
        }
      }
      return out;
    }
    function clipSeg(a, b) {
      if (a[2] < NEAR && b[2] < NEAR) return null;
      if (a[2] < NEAR || b[2] < NEAR) {
        var s = (NEAR - a[2]) / (b[2] - a[2]);
        var m = [a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), NEAR];
        if (a[2] < NEAR) a = m; else b = m;
      }
      return [a, b];
    }

    // ---- scene items -------------------------------------------------------------------------
    var items, shadows, xrays, bbox, drawRobotShadow;
    function rgb(c, k, spec) {
      function ch(v) { return Math.max(0, Math.min(255, Math.round(v * k + 255 * spec))); }
      return 'rgb(' + ch(c[0]) + ',' + ch(c[1]) + ',' + ch(c[2]) + ')';
    }
    function shade(col, n) {
      var l = Math.max(0, dot(n, LIGHT));
      var h = dot(n, unit(sub(LIGHT, fwd)));
      var spec = h > 0 ? 0.28 * Math.pow(h, 30) : 0;
      return rgb(col, 0.38 + 0.1 * n[2] + 0.6 * l, spec);
    }
    // One polygon of a closed mesh with outward normal n; robot parts cast a shadow.
    function face(pts, n, col, robot) {
      if (robot && drawRobotShadow && dot(n, LIGHT) > 0) {
        shadows.push(pts.map(function (p) {
          var s = Math.max(p[2], 0) / LIGHT[2];
          return [p[0] - LIGHT[0] * s, p[1] - LIGHT[1] * s, 0.001];
        }));
      }
      if (dot(n, sub(pts[0], eye)) >= 0) return;
      var c = clipPoly(pts.map(toCam));
      if (c.length < 3) return;
      var d = 0;
      for (var i = 0; i < c.length; i++) d += c[i][2];
      var p2 = c.map(proj);
      if (robot) {
        for (i = 0; i < p2.length; i++) {
          bbox[0] = Math.min(bbox[0], p2[i][0]); bbox[1] = Math.min(bbox[1], p2[i][1]);
          bbox[2] = Math.max(bbox[2], p2[i][0]); bbox[3] = Math.max(bbox[3], p2[i][1]);
        }
      }
      items.push({ d: d / c.length, poly: p2, color: shade(col, n) });
    }
    function segment(a, b, color, width, xray) {
      var s = clipSeg(toCam(a), toCam(b));
      if (!s) return;
      var seg = [proj(s[0]), proj(s[1])];
      items.push({ d: 0.5 * (s[0][2] + s[1][2]), seg: seg, color: color, width: width });
      if (xray) xrays.push({ seg: seg, color: color, width: width });
    }
    function box(R, c, size, col) {
      var ax = [[R[0], R[3], R[6]], [R[1], R[4], R[7]], [R[2], R[5], R[8]]];
      var hs = [size[0] / 2, size[1] / 2, size[2] / 2];
      function corner(sx, sy, sz) {
        return add(add(add(c, mul(ax[0], sx * hs[0])), mul(ax[1], sy * hs[1])), mul(ax[2], sz * hs[2]));
      }
      for (var a = 0; a < 3; a++) {
        for (var sgn = -1; sgn <= 1; sgn += 2) {
          var b = (a + 1) % 3, e = (a + 2) % 3, pts = [];
          [[-1, -1], [1, -1], [1, 1], [-1, 1]].forEach(function (uv) {
            var s = [0, 0, 0];
            s[a] = sgn; s[b] = uv[0]; s[e] = uv[1];
            pts.push(corner(s[0], s[1], s[2]));
          });
          face(pts, mul(ax[a], sgn), col, true);
        }
      }
    }
    function basis(w) {
      var u = unit(cross(w, Math.abs(w[2]) < 0.9 ? [0, 0, 1] : [1, 0, 0]));
      return [u, cross(w, u)];
    }
    function cylinder(a, b, r, col, sides, robot) {
      var ax = sub(b, a), L = norm(ax);
      if (L < 1e-9) return;
      var w = mul(ax, 1 / L), uv = basis(w);
      function dir(th) { return add(mul(uv[0], Math.cos(th)), mul(uv[1], Math.sin(th))); }
      for (var i = 0; i < sides; i++) {
        var th0 = 2 * Math.PI * i / sides, th1 = 2 * Math.PI * (i + 1) / sides;
        var d0 = mul(dir(th0), r), d1 = mul(dir(th1), r);
        face([add(a, d0), add(a, d1), add(b, d1), add(b, d0)], dir(0.5 * (th0 + th1)), col, robot);
      }
    }
    function sphere(c, r, col, rings, segs, robot) {
      function pt(i, j) {
        var phi = Math.PI * i / rings - Math.PI / 2, th = 2 * Math.PI * j / segs;
        return [Math.cos(phi) * Math.cos(th), Math.cos(phi) * Math.sin(th), Math.sin(phi)];
      }
      for (var i = 0; i < rings; i++) {
        for (var j = 0; j < segs; j++) {
          var n = unit(add(add(pt(i, j), pt(i + 1, j + 1)), add(pt(i + 1, j), pt(i, j + 1))));
          var q = [pt(i, j), pt(i, j + 1), pt(i + 1, j + 1), pt(i + 1, j)];
          if (i === 0) q.splice(1, 1); else if (i === rings - 1) q.splice(3, 1);
          face(q.map(function (p) { return add(c, mul(p, r)); }), n, col, robot);
        }
      }
    }
    function cone(base, tip, r, col, sides, robot) {
      var ax = sub(tip, base), L = norm(ax);
      if (L < 1e-9) return;
      var w = mul(ax, 1 / L), uv = basis(w), cap = [];
      function dir(th) { return add(mul(uv[0], Math.cos(th)), mul(uv[1], Math.sin(th))); }
      for (var i = 0; i < sides; i++) {
        var th0 = 2 * Math.PI * i / sides, th1 = 2 * Math.PI * (i + 1) / sides;
        var n = unit(add(mul(dir(0.5 * (th0 + th1)), L), mul(w, r)));
        face([add(base, mul(dir(th0), r)), add(base, mul(dir(th1), r)), tip], n, col, robot);
        cap.push(add(base, mul(dir(th0), r)));
      }
      face(cap, mul(w, -1), col, robot);
    }
    function arrow(from, vec, r, col, robot) {
      var L = norm(vec);
      if (L < 1e-6) return;
      var head = Math.min(0.35 * L, 7 * r), w = mul(vec, 1 / L);
      var neck = add(from, mul(w, L - head));
      cylinder(from, neck, r, col, 10, robot);
      cone(neck, add(from, vec), 2.4 * r, col, 12, robot);
    }

    // ---- colours -----------------------------------------------------------------------------
    function hex(s) { return [parseInt(s.slice(1, 3), 16), parseInt(s.slice(3, 5), 16), parseInt(s.slice(5, 7), 16)]; }
    var C_BASE = hex('#4d6079'), C_LINK = hex('#a9b4bf'), C_JOINT = hex('#2f3843');
    var C_STANCE = hex('#e8833a'), C_SWING = hex('#3d8fd9'), C_PUSH = hex('#d62828');
    var S_PATH = '#1f4e99', S_PLAN = '#1f9d55';

    // ---- drawing -----------------------------------------------------------------------------
    var canvas = document.getElementById('ocs-canvas');
    var ctx = canvas.getContext('2d');
    if (!ctx) throw new Error('no 2D canvas context');
    var hideRobot = false, follow = true, playing = true, speed = 1, time = t0, dirty = true;
    var firstDrawn = false, lastProbe = null;

    function polyPath(p2) {
      ctx.moveTo(p2[0][0], p2[0][1]);
      for (var i = 1; i < p2.length; i++) ctx.lineTo(p2[i][0], p2[i][1]);
      ctx.closePath();
    }
    function groundLine(a, b, style, width, alpha) {
      var s = clipSeg(toCam(a), toCam(b));
      if (!s) return;
      var p = proj(s[0]), q = proj(s[1]);
      ctx.globalAlpha = alpha;
      ctx.strokeStyle = style;
      ctx.lineWidth = width;
      ctx.beginPath();
      ctx.moveTo(p[0], p[1]);
      ctx.lineTo(q[0], q[1]);
      ctx.stroke();
    }
    function drawGround(w, h) {
      var sky = ctx.createLinearGradient(0, 0, 0, h);
      sky.addColorStop(0, '#c9d6e3');
      sky.addColorStop(1, '#eef2f6');
      ctx.fillStyle = sky;
      ctx.fillRect(0, 0, w, h);
      var tx = cam.target[0], ty = cam.target[1], G = 400;
      var g = clipPoly([[tx - G, ty - G, 0], [tx + G, ty - G, 0], [tx + G, ty + G, 0], [tx - G, ty + G, 0]].map(toCam));
      if (g.length >= 3) {
        ctx.fillStyle = '#e3e6e2';
        ctx.beginPath();
        polyPath(g.map(proj));
        ctx.fill();
      }
      // Grid every 0.25 m (metre lines darker), fading with the distance from the target.
      var R = 7, step = 0.25, x0 = Math.floor((tx - R) / step) * step, y0 = Math.floor((ty - R) / step) * step;
      for (var axis = 0; axis < 2; axis++) {
        for (var c = 0; c <= 2 * R / step + 1; c++) {
          var v = (axis === 0 ? x0 : y0) + c * step, major = Math.abs(v - Math.round(v)) < 1e-6;
          for (var s = 0; s < 2 * R / 0.5 + 1; s++) {
            var u0 = (axis === 0 ? y0 : x0) + s * 0.5, u1 = u0 + 0.5;
            var a = axis === 0 ? [v, u0, 0] : [u0, v, 0], b = axis === 0 ? [v, u1, 0] : [u1, v, 0];
            var d = Math.hypot(0.5 * (a[0] + b[0]) - tx, 0.5 * (a[1] + b[1]) - ty);
            var fade = Math.max(0, 1 - d / R);
            if (fade <= 0) continue;
            groundLine(a, b, major ? '#7d8a96' : '#9aa5ae', major ? 1.3 : 0.7, (major ? 0.7 : 0.45) * fade * fade);
          }
        }
      }
      ctx.globalAlpha = 1;
      // Haze over the far ground, from the horizon down.
      var hd = unit([fwd[0], fwd[1], 0]), hz = dot(hd, fwd);
      if (hz > 1e-3) {
        var yh = cy - focal * dot(hd, up) / hz;
        if (yh < h) {
          var haze = ctx.createLinearGradient(0, yh, 0, yh + 0.3 * h);
          haze.addColorStop(0, 'rgba(224,232,240,0.95)');
          haze.addColorStop(1, 'rgba(224,232,240,0)');
          ctx.fillStyle = haze;
          ctx.fillRect(0, Math.max(0, yh - 1), w, 0.3 * h + 1);
        }
      }
    }
    function drawShadows() {
      ctx.beginPath();
      shadows.forEach(function (poly) {
        var c = clipPoly(poly.map(toCam));
        if (c.length < 3) return;
        var p2 = c.map(proj), area = 0;
        for (var i = 0; i < p2.length; i++) {
          var a = p2[i], b = p2[(i + 1) % p2.length];
          area += a[0] * b[1] - b[0] * a[1];
        }
        if (area < 0) p2.reverse();
        polyPath(p2);
      });
      ctx.fillStyle = 'rgba(30,40,55,0.22)';
      ctx.fill('nonzero');
    }
    function drawItems() {
      items.sort(function (a, b) { return b.d - a.d; });
      ctx.lineJoin = 'round';
      ctx.lineCap = 'round';
      items.forEach(function (it) {
        ctx.beginPath();
        if (it.poly) {
          polyPath(it.poly);
          ctx.fillStyle = it.color;
          ctx.fill();
          // Hairline in the same colour hides the anti-aliasing seams between faces.
          ctx.strokeStyle = it.color;
          ctx.lineWidth = 0.7;
          ctx.stroke();
        } else {
          ctx.moveTo(it.seg[0][0], it.seg[0][1]);
          ctx.lineTo(it.seg[1][0], it.seg[1][1]);
          ctx.strokeStyle = it.color;
          ctx.lineWidth = it.width;
          ctx.stroke();
        }
      });
    }
    function pathPoints(arr, count) {
      // Points at least 1 cm apart.
      var pts = [], last = null;
      for (var i = 0; i < count; i++) {
        var p = [arr[3 * i], arr[3 * i + 1], arr[3 * i + 2]];
        if (!last || norm(sub(p, last)) >= 0.01 || i === count - 1) { pts.push(p); last = p; }
      }
      return pts;
    }
    function polyline(pts, style, width, onGround) {
      for (var i = 0; i + 1 < pts.length; i++) {
        if (onGround) {
          groundLine([pts[i][0], pts[i][1], 0.002], [pts[i + 1][0], pts[i + 1][1], 0.002], style, width, 0.35);
        } else {
          segment(pts[i], pts[i + 1], style, width, true);
        }
      }
      ctx.globalAlpha = 1;
    }

    function render() {
      var dpr = window.devicePixelRatio || 1;
      var w = canvas.clientWidth || window.innerWidth, h = canvas.clientHeight || window.innerHeight;
      if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
        canvas.width = Math.round(w * dpr);
        canvas.height = Math.round(h * dpr);
      }
      ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
      var P = pose(time);
      if (follow) cam.target = [P.pb[0], P.pb[1], 0.55 * P.pb[2]];
      setupView(w, h);
      items = [];
      shadows = [];
      xrays = [];
      bbox = [Infinity, Infinity, -Infinity, -Infinity];
      drawRobotShadow = !hideRobot;
      drawGround(w, h);

      // CoM: executed path up to now, latest plan; their ground traces.
      var path = pathPoints(COM, P.k + 1);
      path.push(P.com);
      var pi = planAt(time), plan = pi >= 0 ? pathPoints(PLANS[pi].com, PLANS[pi].com.length / 3) : [];
      polyline(plan, S_PLAN, 1.5, true);
      polyline(path, S_PATH, 1.5, true);
      polyline(plan, S_PLAN, 2.2, false);
      polyline(path, S_PATH, 2.6, false);

      var pushLabel = null, pushItems = [];
      if (!hideRobot) {
        var box_c = add(P.pb, mv(P.Rb, RB.base_box.center));
        box(P.Rb, box_c, RB.base_box.size, C_BASE);
        P.legs.forEach(function (pts, l) {
          var stance = (P.mode >> l) & 1;
          for (var j = 0; j < 3; j++) cylinder(pts[j], pts[j + 1], RB.link_radius[j], C_LINK, 12, true);
          for (j = 0; j < 3; j++) sphere(pts[j], RB.joint_radius, C_JOINT, 6, 10, true);
          var col = stance ? C_STANCE : C_SWING;
          sphere(pts[3], RB.foot_radius, col, 6, 10, true);
          var f = P.force.slice(3 * l, 3 * l + 3);
          if (norm(f) > 2) arrow(pts[3], mul(f, FORCE_SCALE), 0.011, col, false);
        });
        if (P.push) {
          var mag = norm(P.push), dirn = mul(P.push, 1 / Math.max(mag, 1e-9));
          var len = Math.min(1.2, 0.3 + 2 * mag / weight);
          var tip = sub(P.com, mul(dirn, 0.5 * RB.base_box.size[1] + 0.03));
          var from = sub(tip, mul(dirn, len));
          // Drawn over the robot: a push from the far side must still show.
          var robotItems = items;
          items = [];
          arrow(from, mul(dirn, len), 0.018, C_PUSH, false);
          pushItems = items;
          items = robotItems;
          pushLabel = [from, 'push ' + mag.toFixed(0) + ' N'];
        }
      }
      drawShadows();
      drawItems();
      if (pushItems.length) {
        items = pushItems;
        drawItems();
      }
      // The CoM lines once more, faintly, over the robot (they run through the base), and the
      // CoM itself as a dot.
      ctx.globalAlpha = 0.35;
      xrays.forEach(function (it) {
        ctx.beginPath();
        ctx.moveTo(it.seg[0][0], it.seg[0][1]);
        ctx.lineTo(it.seg[1][0], it.seg[1][1]);
        ctx.strokeStyle = it.color;
        ctx.lineWidth = it.width;
        ctx.stroke();
      });
      ctx.globalAlpha = 1;
      var cc = toCam(P.com);
      if (!hideRobot && cc[2] > NEAR) {
        var pc = proj(cc);
        ctx.beginPath();
        ctx.arc(pc[0], pc[1], 4, 0, 2 * Math.PI);
        ctx.fillStyle = S_PATH;
        ctx.fill();
        ctx.strokeStyle = '#fff';
        ctx.lineWidth = 1.5;
        ctx.stroke();
      }
      if (pushLabel) {
        var c = toCam(pushLabel[0]);
        if (c[2] > NEAR) {
          var p = proj(c);
          ctx.font = '600 12px system-ui, sans-serif';
          ctx.textAlign = 'center';
          ctx.lineJoin = 'round';
          ctx.lineWidth = 3;
          ctx.strokeStyle = 'rgba(255,255,255,0.85)';
          ctx.strokeText(pushLabel[1], p[0], p[1] - 12);
          ctx.fillStyle = '#b01e1e';
          ctx.fillText(pushLabel[1], p[0], p[1] - 12);
        }
      }
      updateReadout(P, pi);
      lastProbe = {
        t: time, frame: P.k, feet: P.legs.map(function (l) { return l[3]; }),
        bbox: bbox[0] <= bbox[2] ? bbox : null, size: [w, h], robot: !hideRobot
      };
      probeEl.textContent = JSON.stringify(lastProbe);
      if (!firstDrawn && !failed) {
        firstDrawn = true;
        statusEl.textContent = 'ok';
        statusEl.dataset.state = 'ok';
      }
    }

    // ---- readout and controls ----------------------------------------------------------------
    var probeEl = document.getElementById('ocs-probe');
    var el = function (id) { return document.getElementById(id); };
    el('ocs-title').textContent = D.title;
    var slider = el('ocs-slider'), playBtn = el('ocs-play'), followBox = el('ocs-follow');
    if (t1 <= t0) slider.disabled = true;
    function updateReadout(P, pi) {
      el('ocs-time').textContent = 't = ' + time.toFixed(3) + ' s  / ' + t1.toFixed(2) + ' s';
      var badges = LEG_NAMES.map(function (n, l) {
        var st = (P.mode >> l) & 1;
        return '<b style="background:' + (st ? '#e8833a' : '#3d8fd9') + '" title="' +
          (st ? 'stance' : 'swing') + '">' + n + '</b>';
      }).join('');
      el('ocs-mode').innerHTML = badges + ' <span style="color:#5b6878">(' + P.mode + ')</span>';
      var mpc = D.mpc_rate_hz != null ? D.mpc_rate_hz.toFixed(0) + ' Hz, ' + PLANS.length + ' plans'
        : (PLANS.length ? 'offline plan' : 'no plan');
      if (pi >= 0 && D.mpc_rate_hz != null) mpc += ' (latest ' + PLANS[pi].t.toFixed(2) + ' s)';
      el('ocs-mpc').textContent = mpc;
      el('ocs-frame').textContent = (P.k + 1) + ' / ' + N;
      slider.value = t1 > t0 ? Math.round((time - t0) / (t1 - t0) * 10000) : 0;
      playBtn.innerHTML = playing ? '&#10074;&#10074;' : '&#9654;';
    }
    function seek(t) {
      time = Math.max(t0, Math.min(t1, +t));
      render();
      return lastProbe;
    }
    function setPlaying(p) { playing = p; dirty = true; }
    playBtn.addEventListener('click', function () {
      if (!playing && time >= t1) time = t0;
      setPlaying(!playing);
    });
    slider.addEventListener('input', function () {
      time = t0 + (t1 - t0) * slider.value / 10000;
      dirty = true;
    });
    el('ocs-speed').addEventListener('change', function (e) { speed = +e.target.value; });
    followBox.addEventListener('change', function () { follow = followBox.checked; dirty = true; });
    function resetView() {
      cam.az = DEFAULT_CAM.az; cam.el = DEFAULT_CAM.el; cam.dist = DEFAULT_CAM.dist;
      follow = followBox.checked = true;
      dirty = true;
    }
    el('ocs-reset').addEventListener('click', resetView);
    canvas.addEventListener('dblclick', resetView);
    var drag = null;
    canvas.addEventListener('contextmenu', function (e) { e.preventDefault(); });
    canvas.addEventListener('pointerdown', function (e) {
      drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 };
      canvas.setPointerCapture(e.pointerId);
    });
    canvas.addEventListener('pointermove', function (e) {
      if (!drag) return;
      var dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      drag.x = e.clientX; drag.y = e.clientY;
      if (drag.pan) {
        follow = followBox.checked = false;
        var k = cam.dist * 0.0016, gf = unit([fwd[0], fwd[1], 0]);
        cam.target = add(cam.target, add(mul(right, -dx * k), mul(gf, dy * k)));
        cam.target[2] = Math.max(0, cam.target[2]);
      } else {
        cam.az -= dx * 0.008;
        cam.el = Math.max(0.03, Math.min(1.5, cam.el + dy * 0.008));
      }
      dirty = true;
    });
    canvas.addEventListener('pointerup', function () { drag = null; });
    canvas.addEventListener('wheel', function (e) {
      e.preventDefault();
      cam.dist = Math.max(0.6, Math.min(30, cam.dist * Math.exp(e.deltaY * 0.0012)));
      dirty = true;
    }, { passive: false });
    window.addEventListener('keydown', function (e) {
      if (e.target && e.target.tagName === 'SELECT') return;
      if (e.key === ' ') { e.preventDefault(); setPlaying(!playing); }
      else if (e.key === 'ArrowRight' || e.key === 'ArrowLeft') {
        var f = frameAt(time)[0] + (e.key === 'ArrowRight' ? 1 : (frameAt(time)[1] > 0 ? 0 : -1));
        playing = false;
        time = T[Math.max(0, Math.min(N - 1, f))];
        dirty = true;
      } else if (e.key === 'f') { follow = followBox.checked = !follow; dirty = true; }
    });
    window.addEventListener('resize', function () { dirty = true; });

    window.ocsReplay = {
      seek: seek,
      play: function () { setPlaying(true); },
      pause: function () { setPlaying(false); },
      time: function () { return time; },
      feet: function () { return pose(time).legs.map(function (l) { return l[3]; }); },
      frameCount: N
    };

    // URL fragment: #t=1.2 seeks and pauses, hide=robot draws the empty scene.
    var hash = {};
    location.hash.replace(/^#/, '').split('&').forEach(function (kv) {
      var i = kv.indexOf('=');
      if (kv) hash[i < 0 ? kv : kv.slice(0, i)] = i < 0 ? '' : decodeURIComponent(kv.slice(i + 1));
    });
    if (hash.hide === 'robot') hideRobot = true;
    if ('t' in hash) {
      playing = false;
      seek(parseFloat(hash.t));
    } else {
      render();
    }

    var last = null;
    function tick(now) {
      if (failed) return;
      if (playing) {
        if (last !== null) {
          time += Math.min(0.1, (now - last) / 1000) * speed;
          if (time > t1) time = t0;
        }
        dirty = true;
      }
      last = now;
      if (dirty) {
        dirty = false;
        try { render(); } catch (e) { fail(e && e.stack ? e.stack : String(e)); return; }
      }
      requestAnimationFrame(tick);
    }
    requestAnimationFrame(tick);
  }
})();
