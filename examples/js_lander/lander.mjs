// A complete flight software for tigerstripe's vehicle socket, in JavaScript, written from
// protocol/SPEC.md (sections 3, 4, 5.4 and 11) alone.
//
//     node lander.mjs HOST PORT [SEED] [TOKEN]
//
// Navigation: strapdown integration of the IMU increments from the handover state, with the
// Lidar as an altimeter (the median height of its points below the lander). Guidance: a
// velocity-tracking law toward the nominal target, a descent rate that falls with the height
// above the ground, a hover below 25 m until the lander is over the target, and 0.7 m/s at the
// end. Control: thrust vector = mass x (commanded acceleration - gravity), the thrust axis held
// within 20 deg of vertical.
//
// Stated accuracy: horizontally it knows only the handover and the IMU, so the touchdown lies
// within 3 handover sigmas (SPEC.md 11.3) plus the IMU's drift of the nominal target: within
// 20 m after the two minutes of a 200 m gate on test_small, at under 1.0 m/s down and 0.3 m/s
// sideways. It has no hazard detection, so it lands on whatever ground is there.
// Prints one JSON line: the plant's score and this software's own estimate; exits 0 on landing.

import net from "node:net";
import { encode, decode } from "@msgpack/msgpack";

const [host, portText, seedText, token] = process.argv.slice(2);
if (!host || !portText) {
  console.error("usage: node lander.mjs HOST PORT [SEED] [TOKEN]");
  process.exit(2);
}

// ---------------------------------------------------------------- framing (SPEC.md 3)
class Connection {
  constructor(socket) {
    this.socket = socket;
    this.buffer = Buffer.alloc(0);
    this.waiting = [];
    this.nextId = 0;
    socket.on("data", (chunk) => {
      this.buffer = Buffer.concat([this.buffer, chunk]);
      this.drain();
    });
    socket.on("error", (err) => this.fail(err));
    socket.on("close", () => this.fail(new Error("the plant closed the connection")));
  }
  drain() {
    while (this.buffer.length >= 4) {
      const n = this.buffer.readUInt32BE(0);
      if (this.buffer.length < 4 + n) return;
      const message = decode(this.buffer.subarray(4, 4 + n));
      this.buffer = this.buffer.subarray(4 + n);
      const next = this.waiting.shift();
      if (next) next.resolve(message);
    }
  }
  fail(err) {
    for (const w of this.waiting.splice(0)) w.reject(err);
  }
  send(message) {
    const payload = encode(message);
    const header = Buffer.alloc(4);
    header.writeUInt32BE(payload.length, 0);
    this.socket.write(Buffer.concat([header, Buffer.from(payload)]));
    return new Promise((resolve, reject) => this.waiting.push({ resolve, reject }));
  }
  async request(op, fields = {}) {
    this.nextId += 1;
    const reply = await this.send({ op, id: this.nextId, ...fields });
    if (reply.op === "error") throw new Error(`${op}: ${reply.code}: ${reply.message}`);
    return reply;
  }
}

function float64s(bin) {
  // msgpack bin -> Float64Array (copied, so that the view is 8-byte aligned); little-endian (SPEC.md 1)
  const copy = new Uint8Array(bin.length);
  copy.set(bin);
  return new Float64Array(copy.buffer);
}

function float32s(bin) {
  const copy = new Uint8Array(bin.length);
  copy.set(bin);
  return new Float32Array(copy.buffer);
}

// ---------------------------------------------------------------- vectors and rotations
const add = (a, b) => a.map((x, i) => x + b[i]);
const sub = (a, b) => a.map((x, i) => x - b[i]);
const scale = (a, k) => a.map((x) => x * k);
const dot = (a, b) => a.reduce((s, x, i) => s + x * b[i], 0);
const norm = (a) => Math.sqrt(dot(a, a));
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const clampNorm = (a, max) => (norm(a) > max ? scale(a, max / norm(a)) : a);

function quatMultiply([w1, x1, y1, z1], [w2, x2, y2, z2]) {
  return [w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
          w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2];
}

function quatFromRotvec(v) {
  const angle = norm(v);
  if (angle < 1e-12) return [1, v[0] / 2, v[1] / 2, v[2] / 2];
  const s = Math.sin(angle / 2) / angle;
  return [Math.cos(angle / 2), v[0] * s, v[1] * s, v[2] * s];
}

function quatNormalise(q) {
  const n = norm(q);
  return q.map((x) => x / n);
}

function rotate(q, v) {
  // R(q) v for q_scene_body: body -> scene
  const [w, x, y, z] = q;
  const R = [
    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ];
  return R.map((row) => dot(row, v));
}

function rotateInverse(q, v) {
  return rotate([q[0], -q[1], -q[2], -q[3]], v);
}

function quatFromAxes(xb, yb, zb) {
  // rotation matrix with columns xb, yb, zb (body axes in the scene) -> quaternion
  const m = [[xb[0], yb[0], zb[0]], [xb[1], yb[1], zb[1]], [xb[2], yb[2], zb[2]]];
  const tr = m[0][0] + m[1][1] + m[2][2];
  let q;
  if (tr > 0) {
    const s = 2 * Math.sqrt(tr + 1);
    q = [0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s];
  } else if (m[0][0] > m[1][1] && m[0][0] > m[2][2]) {
    const s = 2 * Math.sqrt(1 + m[0][0] - m[1][1] - m[2][2]);
    q = [(m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s];
  } else if (m[1][1] > m[2][2]) {
    const s = 2 * Math.sqrt(1 + m[1][1] - m[0][0] - m[2][2]);
    q = [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s];
  } else {
    const s = 2 * Math.sqrt(1 + m[2][2] - m[0][0] - m[1][1]);
    q = [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s];
  }
  q = quatNormalise(q);
  return q[0] < 0 ? q.map((x) => -x) : q;
}

function attitudeFor(thrustAxis, heading) {
  // body +z along the thrust axis, body +x toward the heading (projected)
  const zb = scale(thrustAxis, 1 / norm(thrustAxis));
  let xb = sub(heading, scale(zb, dot(heading, zb)));
  xb = scale(xb, 1 / norm(xb));
  return quatFromAxes(xb, cross(zb, xb), zb);
}

// ---------------------------------------------------------------- flight software
const TILT_MAX_RAD = (20 * Math.PI) / 180;
const G0 = 9.80665;

async function fly() {
  const socket = net.createConnection({ host, port: Number(portText) });
  await new Promise((resolve, reject) => { socket.once("connect", resolve); socket.once("error", reject); });
  socket.setNoDelay(true);
  const conn = new Connection(socket);
  const hello = await conn.send({ op: "hello", protocol: 1, client: "js-lander", ...(token ? { token } : {}) });
  if (hello.op !== "hello" || hello.sensor !== "vehicle") throw new Error(`not a vehicle socket: ${JSON.stringify(hello)}`);
  const model = hello.model;
  const vehicle = model.vehicle;
  const dt = model.dt_s;
  const gEff = model.effective_gravity_at_target_m_per_s2;
  const omegaScene = model.rotation_rate_scene_rad_per_s;
  const lidar = model.sensors.lidar;
  const T = lidar.T_body_sensor; // row-major 4x4, p_body = T p_sensor

  const reset = await conn.request("reset", seedText === undefined ? {} : { seed: Number(seedText) });
  const target = reset.nominal_target_m;
  let p = reset.handover.position_m.slice();
  let v = reset.handover.velocity_m_per_s.slice();
  let q = reset.handover.attitude_wxyz.slice();
  let mass = vehicle.wet_mass_kg;
  let groundZ = target[2];        // until the Lidar measures the ground below
  let steps = 0;
  let altimeterFixes = 0;

  const altimeter = (frames) => {
    for (const f of frames) {
      if (f.sensor !== "lidar" || !f.count) continue;
      const pts = float32s(f.points_m);
      const heights = [];
      for (let i = 0; i < f.count; i++) {
        const ps = [pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]];
        const pb = [0, 1, 2].map((r) => T[4 * r] * ps[0] + T[4 * r + 1] * ps[1] + T[4 * r + 2] * ps[2] + T[4 * r + 3]);
        heights.push(rotate(q, pb)[2]);   // the ground point's height relative to the lander
      }
      heights.sort((a, b) => a - b);
      const below = heights[Math.floor(heights.length / 2)];
      if (Number.isFinite(below)) {
        groundZ = p[2] + below;
        altimeterFixes += 1;
      }
    }
  };
  altimeter(reset.frames);

  for (;;) {
    // guidance: velocity tracking toward the target, descent rate by height above the ground
    const h = p[2] - groundZ;
    const offset = [target[0] - p[0], target[1] - p[1]];
    const dist = Math.hypot(offset[0], offset[1]);
    const vDesH = clampNorm(scale(offset, 0.12), dist > 20 ? 6.0 : 2.0);
    let vzDes = -Math.min(Math.max(0.06 * h, 0.7), 6.0);
    if (h < 25 && dist > 3) vzDes = Math.max(vzDes, -0.1 * Math.max(h - 5, 0));
    const speedH = Math.hypot(v[0], v[1]);
    // the last metres: no lateral command, and down only once the sideways motion is damped
    const terminal = h < 8;
    if (terminal) vzDes = speedH < 0.15 ? -0.7 : 0.0;
    const aH = clampNorm(scale(sub(terminal ? [0, 0] : vDesH, [v[0], v[1]]), terminal ? 1.0 : 0.5), 0.6);
    const aZ = 0.8 * (vzDes - v[2]);
    // control: thrust vector, tilt-limited
    let thrust = scale(sub([aH[0], aH[1], aZ], gEff), mass);
    const horiz = Math.hypot(thrust[0], thrust[1]);
    const maxHoriz = Math.tan(TILT_MAX_RAD) * Math.max(thrust[2], 1e-3);
    if (thrust[2] <= 0) thrust = [0, 0, 1e-3];
    else if (horiz > maxHoriz) thrust = [thrust[0] * maxHoriz / horiz, thrust[1] * maxHoriz / horiz, thrust[2]];
    const magnitude = Math.min(Math.max(norm(thrust), vehicle.thrust_min_N), vehicle.thrust_max_N);
    const attitude = attitudeFor(thrust, vehicle.heading_scene);
    const m = await conn.request("step", { thrust_N: magnitude, duration_s: dt, attitude_wxyz: attitude });
    steps += 1;
    mass -= (magnitude * dt) / (vehicle.isp_s * G0 * Math.cos((vehicle.cant_deg * Math.PI) / 180));

    // navigation: strapdown on the IMU increments (SPEC.md 11.4), gravity and Coriolis
    const dv = float64s(m.imu_delta_v_body_m_per_s);
    const dth = float64s(m.imu_delta_angle_body_rad);
    const period = m.imu_count ? dt / m.imu_count : 0;
    for (let k = 0; k < m.imu_count; k++) {
      const spin = rotateInverse(q, omegaScene);   // the gyro adds the planet's spin: remove it
      const rel = [dth[3 * k] - spin[0] * period, dth[3 * k + 1] - spin[1] * period, dth[3 * k + 2] - spin[2] * period];
      q = quatNormalise(quatMultiply(q, quatFromRotvec(rel)));
      const coriolis = scale(cross(omegaScene, v), -2);
      const a = add(add(scale(rotate(q, [dv[3 * k], dv[3 * k + 1], dv[3 * k + 2]]), 1 / period), gEff), coriolis);
      p = add(p, add(scale(v, period), scale(a, 0.5 * period * period)));
      v = add(v, scale(a, period));
    }
    altimeter(m.frames);
    if (m.done || m.contact) break;
  }
  const score = await conn.request("score", { estimate_position_m: p, estimate_velocity_m_per_s: v });
  socket.end();
  const { op, id, ...verdict } = score;
  console.log(JSON.stringify({ ...verdict, steps, altimeter_fixes: altimeterFixes, estimate_position_m: p }));
  return score.landed ? 0 : 1;
}

fly().then((code) => process.exit(code), (err) => { console.error(`js-lander: ${err.message}`); process.exit(1); });
