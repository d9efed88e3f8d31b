// vg3s viewer: one predicted sample (voxels, Gaussians, cameras, metrics) drawn with three.js (global THREE).
// The data is the JSON block #vg3s-data that vg3s.viz.viewer writes; errors go to the panel and the title, so a
// headless browser (and a person) sees them.
(function () {
  'use strict';
  const errors = document.getElementById('errors');
  function fail(msg) {
    document.title = 'vg3s viewer: error';
    errors.hidden = false;
    errors.textContent += msg + '\n';
  }
  window.addEventListener('error', (ev) => fail(String(ev.message)));
  window.addEventListener('unhandledrejection', (ev) => fail(String(ev.reason)));

  const data = JSON.parse(document.getElementById('vg3s-data').textContent);
  const [X, Y, Z] = data.grid.shape;
  const lower = data.grid.lower;
  const vs = data.grid.voxel_size;

  function decode(b64, Type) {  // little-endian typed array from base64 (vg3s writes '<u4' / '<f4')
    const bin = atob(b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  // ---------------------------------------------------------------- page: cameras, metrics, legend
  document.getElementById('token').textContent = data.token;
  const cams = document.getElementById('cams');
  for (const cam of data.cameras) {
    const fig = document.createElement('figure');
    const img = document.createElement('img');
    img.src = cam.src;
    img.alt = cam.name;
    const cap = document.createElement('figcaption');
    cap.textContent = cam.name;
    fig.append(img, cap);
    cams.append(fig);
  }
  cams.hidden = data.cameras.length === 0;
  const metrics = document.getElementById('metrics');
  const pct = (v) => (v === null || v === undefined || Number.isNaN(v) ? '-' : (100 * v).toFixed(1));
  for (const [name, value] of [['SC IoU', data.metrics.sc_iou], ['SSC mIoU', data.metrics.ssc_miou]]) {
    if (value === undefined) continue;
    const tr = metrics.insertRow();
    tr.insertCell().textContent = name;
    tr.insertCell().textContent = pct(value);
  }
  for (const [name, value] of [['Gaussians', data.gaussians ? data.gaussians.count : 0]]) {
    const tr = metrics.insertRow();
    tr.insertCell().textContent = name;
    tr.insertCell().textContent = String(value);
  }

  // ---------------------------------------------------------------- three.js scene
  const canvas = document.getElementById('view');
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: false });
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.setClearColor(0x15171c);
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(45, 1, 0.1, 2000);
  camera.up.set(0, 0, 1);  // the LiDAR / ego frame is z-up
  scene.add(new THREE.AmbientLight(0xffffff, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 1.4);
  sun.position.set(0.3, -0.5, 1.0);  // faces of different orientation get different shades
  scene.add(sun);

  const materials = {};
  for (const c of data.classes) materials[c.id] = new THREE.MeshLambertMaterial({ color: c.color });

  // voxels: per class, the faces that show (bit d of a voxel's mask: the quad data.faces[d]) as one merged mesh
  function voxelGroup(sets) {
    const group = new THREE.Group();
    for (const [label, set] of Object.entries(sets)) {
      const idx = decode(set.index, Uint32Array);  // flat indices, C order of [X, Y, Z]
      const mask = decode(set.mask, Uint8Array);
      let faces = 0;
      for (let n = 0; n < mask.length; n++) for (let d = 0; d < 6; d++) faces += (mask[n] >> d) & 1;
      const pos = new Float32Array(12 * faces), nor = new Float32Array(12 * faces);
      const tri = new Uint32Array(6 * faces);
      let f = 0;
      for (let n = 0; n < idx.length; n++) {
        const v = idx[n];
        const cell = [Math.floor(v / (Y * Z)), Math.floor(v / Z) % Y, v % Z];
        for (let d = 0; d < 6; d++) {
          if (!((mask[n] >> d) & 1)) continue;
          const face = data.faces[d];
          for (let c = 0; c < 4; c++) {
            for (let a = 0; a < 3; a++) {
              pos[12 * f + 3 * c + a] = lower[a] + (cell[a] + face.corners[c][a]) * vs;
              nor[12 * f + 3 * c + a] = face.normal[a];
            }
          }
          tri.set([4 * f, 4 * f + 1, 4 * f + 2, 4 * f, 4 * f + 2, 4 * f + 3], 6 * f);
          f++;
        }
      }
      const geometry = new THREE.BufferGeometry();
      geometry.setAttribute('position', new THREE.BufferAttribute(pos, 3));
      geometry.setAttribute('normal', new THREE.BufferAttribute(nor, 3));
      geometry.setIndex(new THREE.BufferAttribute(tri, 1));
      const mesh = new THREE.Mesh(geometry, materials[label]);
      mesh.userData.label = Number(label);
      mesh.userData.faces = faces;
      group.add(mesh);
    }
    return group;
  }

  // Gaussians: per class, 11 floats each (mean 3, scale 3, quaternion w x y z, opacity), by opacity descending,
  // so the opacity slider only changes each mesh's instance count
  const sphere = new THREE.IcosahedronGeometry(1, 1);
  function gaussianGroup(sets) {
    const group = new THREE.Group();
    const m = new THREE.Matrix4(), p = new THREE.Vector3(), q = new THREE.Quaternion(), s = new THREE.Vector3();
    for (const [label, b64] of Object.entries(sets)) {
      const a = decode(b64, Float32Array);
      const n = a.length / 11;
      const mesh = new THREE.InstancedMesh(sphere, materials[label], n);
      const opacity = new Float32Array(n);
      for (let g = 0; g < n; g++) {
        const o = 11 * g;
        p.set(a[o], a[o + 1], a[o + 2]);
        s.set(a[o + 3], a[o + 4], a[o + 5]);
        q.set(a[o + 7], a[o + 8], a[o + 9], a[o + 6]);  // THREE.Quaternion is (x, y, z, w)
        mesh.setMatrixAt(g, m.compose(p, q.normalize(), s));
        opacity[g] = a[o + 10];
      }
      mesh.computeBoundingSphere();
      mesh.userData = { label: Number(label), opacity };
      group.add(mesh);
    }
    return group;
  }

  function egoCar() {
    const car = new THREE.Group();
    const body = new THREE.Mesh(new THREE.BoxGeometry(1.9, 4.5, 1.5), new THREE.MeshLambertMaterial({ color: 0xe8e8e8 }));
    body.position.set(0, 0, -1.05);  // roof 0.3 m below the LiDAR (nuScenes' roof sensor sits ~1.8 m high)
    const nose = new THREE.Mesh(new THREE.ConeGeometry(0.6, 1.2, 12), new THREE.MeshLambertMaterial({ color: 0xff3030 }));
    nose.position.set(0, 2.9, -1.05);  // ConeGeometry points along +y: the driving direction
    car.add(body, nose);
    car.rotation.z = Math.atan2(data.forward[1], data.forward[0]) - Math.PI / 2;
    return car;
  }

  // side by side: ground truth shifted to the right of the driving direction by the grid's extent plus a gap
  const right = new THREE.Vector3(data.forward[1], -data.forward[0], 0);
  const extent = Math.abs(right.x) * X * vs + Math.abs(right.y) * Y * vs;
  const shift = right.clone().multiplyScalar(extent + 4 * vs);
  const pred = new THREE.Group(), gt = new THREE.Group();
  const predVoxels = voxelGroup(data.prediction);
  const gaussians = data.gaussians ? gaussianGroup(data.gaussians.classes) : new THREE.Group();
  pred.add(predVoxels, gaussians, egoCar());
  const gtVoxels = data.ground_truth ? voxelGroup(data.ground_truth) : new THREE.Group();
  gt.add(gtVoxels, egoCar());
  scene.add(pred, gt);

  // ---------------------------------------------------------------- controls
  const controls = new THREE.OrbitControls(camera, canvas);
  const centre = new THREE.Vector3((lower[0] + X * vs / 2), (lower[1] + Y * vs / 2), lower[2]);
  function frame(target) {
    const fwd = new THREE.Vector3(data.forward[0], data.forward[1], 0);
    const d = 1.2 * Math.max(X, Y) * vs + target.clone().sub(centre).length();
    controls.target.copy(target);
    camera.position.copy(target).addScaledVector(fwd, -0.75 * d).add(new THREE.Vector3(0, 0, 0.75 * d));
    controls.update();
  }
  const hidden = new Set();
  let mode = 'pred';
  function apply() {
    const voxels = document.getElementById('show-voxels').checked;
    const showG = document.getElementById('show-gaussians').checked;
    const showEgo = document.getElementById('show-ego').checked;
    pred.visible = mode !== 'gt';
    gt.visible = mode !== 'pred' && !!data.ground_truth;
    gt.position.copy(mode === 'both' ? shift : new THREE.Vector3());
    predVoxels.visible = gtVoxels.visible = voxels;
    gaussians.visible = showG;
    for (const grp of [pred, gt]) grp.children[grp.children.length - 1].visible = showEgo;
    for (const grp of [predVoxels, gtVoxels, gaussians]) {
      for (const mesh of grp.children) mesh.visible = !hidden.has(mesh.userData.label);
    }
    const t = Number(document.getElementById('opacity').value);
    document.getElementById('opacity-value').textContent = t.toFixed(2);
    for (const mesh of gaussians.children) {
      const op = mesh.userData.opacity;
      let n = 0;
      while (n < op.length && op[n] >= t) n++;
      mesh.count = n;
    }
    render();
  }
  for (const el of document.querySelectorAll('input[name=mode]')) {
    el.addEventListener('change', () => {
      mode = el.value;
      frame(mode === 'both' ? centre.clone().addScaledVector(shift, 0.5) : centre);
      apply();
    });
  }
  for (const id of ['show-voxels', 'show-gaussians', 'show-ego', 'opacity']) {
    document.getElementById(id).addEventListener('input', apply);
  }
  const legend = document.getElementById('legend');
  for (const c of data.classes) {
    const row = document.createElement('label');
    row.className = c.pred || c.gt ? 'row' : 'row none';  // classes in neither grid are dimmed
    const tick = document.createElement('input');
    tick.type = 'checkbox';
    tick.checked = true;
    tick.addEventListener('change', () => { if (tick.checked) hidden.delete(c.id); else hidden.add(c.id); apply(); });
    const sw = document.createElement('span');
    sw.className = 'swatch';
    sw.style.background = c.color;
    const name = document.createElement('span');
    name.textContent = c.name;
    const num = document.createElement('span');
    num.className = 'num';
    num.textContent = `${c.pred} / ${data.ground_truth ? c.gt : '-'}` + (c.iou === undefined ? '' : `, ${pct(c.iou)}`);
    row.append(tick, sw, name, num);
    legend.append(row);
  }

  // ---------------------------------------------------------------- rendering (on demand)
  let frames = 0;
  function render() {
    renderer.render(scene, camera);
    frames++;
  }
  function resize() {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
    render();
  }
  controls.addEventListener('change', render);
  window.addEventListener('resize', resize);
  frame(centre);
  resize();
  apply();
  // for tests and benchmarks: frames drawn, and a way to draw every animation frame for `seconds`
  window.vg3sViewer = {
    ready: true,
    frames: () => frames,
    faces: () => [predVoxels, gtVoxels].reduce((n, g) => n + g.children.reduce((m, c) => m + c.userData.faces, 0), 0),
    spin(seconds) {
      return new Promise((resolve) => {
        const t0 = performance.now(), f0 = frames;
        const step = () => {
          camera.position.sub(controls.target).applyAxisAngle(camera.up, 0.01).add(controls.target);
          camera.lookAt(controls.target);
          render();
          if (performance.now() - t0 < 1000 * seconds) requestAnimationFrame(step);
          else resolve((frames - f0) / ((performance.now() - t0) / 1000));
        };
        requestAnimationFrame(step);
      });
    },
  };
  if (document.title !== 'vg3s viewer: error') document.title = 'vg3s viewer: ' + data.token;
})();
