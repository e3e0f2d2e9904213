// The ponymitsuba motion viewer: three.js, GLTFLoader and OrbitControls bundled into one classic script
// (static/ponymitsuba-viewer.min.js, global PonyViewer) so the page needs no network and no module loading.
//
// PonyViewer.start(element, config): config = {models: [{name, url}], autoplay: true}.
// The URL hash picks the state: #model=I&motion=J&t=SECONDS (t: paused at that time, for screenshots).
// When a model is shown, element.dataset.state = "ready" (or "error") and window.ponyViewer holds the state.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

function hashParams() {
  const out = {};
  for (const part of window.location.hash.replace(/^#/, '').split('&')) {
    const [k, v] = part.split('=');
    if (k) out[decodeURIComponent(k)] = decodeURIComponent(v || '');
  }
  return out;
}

function option(select, value, label) {
  const o = document.createElement('option');
  o.value = String(value);
  o.textContent = label;
  select.appendChild(o);
}

export function start(root, config) {
  const params = hashParams();
  const models = config.models || [];
  root.classList.add('pony-viewer');
  const bar = document.createElement('div');
  bar.className = 'pony-bar';
  const modelSelect = document.createElement('select');
  modelSelect.title = 'model';
  models.forEach((m, i) => option(modelSelect, i, m.name));
  const motionSelect = document.createElement('select');
  motionSelect.title = 'motion';
  const play = document.createElement('button');
  play.type = 'button';
  const slider = document.createElement('input');
  slider.type = 'range';
  slider.min = '0';
  slider.step = '0.001';
  const clock = document.createElement('span');
  clock.className = 'pony-time';
  const label = (text, el) => { const l = document.createElement('label'); l.textContent = text + ' '; l.appendChild(el); return l; };
  if (models.length > 1) bar.appendChild(label('model', modelSelect));
  bar.appendChild(label('motion', motionSelect));
  bar.appendChild(play);
  bar.appendChild(slider);
  bar.appendChild(clock);
  const view = document.createElement('div');
  view.className = 'pony-view';
  root.appendChild(bar);
  root.appendChild(view);

  const state = { ready: false, error: null, model: -1, motion: -1, time: 0, playing: !('t' in params) && config.autoplay !== false };
  window.ponyViewer = state;

  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (err) {
    state.error = 'WebGL is not available: ' + err.message;
    view.textContent = state.error;
    root.dataset.state = 'error';
    return state;
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.outputColorSpace = THREE.SRGBColorSpace;
  view.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xd1dbe6);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x667766, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 2.0);
  sun.position.set(3, 6, 4);
  scene.add(sun);
  const camera = new THREE.PerspectiveCamera(30, 1, 0.01, 1000);
  const controls = new OrbitControls(camera, renderer.domElement);
  const grid = new THREE.GridHelper(10, 20, 0x8899aa, 0xaabbcc);
  scene.add(grid);
  const loader = new GLTFLoader();
  let current = null, mixer = null, action = null, clips = [];

  function resize() {
    const w = view.clientWidth || window.innerWidth, h = view.clientHeight || Math.max(200, window.innerHeight - bar.offsetHeight);
    renderer.setSize(w, h, false);
    renderer.domElement.style.width = w + 'px';
    renderer.domElement.style.height = h + 'px';
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
  }

  // the box the animal sweeps through the motion (9 sampled times, skinned), so that it stays in view
  function motionBox() {
    const box = new THREE.Box3();
    const d = action ? action.getClip().duration : 0;
    for (let k = 0; k <= 8; k++) {
      if (action) { action.time = d * k / 8; mixer.update(0); }
      current.updateMatrixWorld(true);
      current.traverse((o) => {
        if (o.isSkinnedMesh) {
          o.computeBoundingBox();
          box.union(o.boundingBox.clone().applyMatrix4(o.matrixWorld));
        } else if (o.isMesh) {
          box.expandByObject(o);
        }
      });
    }
    return box;
  }

  function frame(box) {
    const size = box.getSize(new THREE.Vector3()).length() || 1;
    const centre = box.getCenter(new THREE.Vector3());
    grid.position.set(centre.x, box.min.y, centre.z);
    grid.scale.setScalar(size / 4);
    camera.position.copy(centre).add(new THREE.Vector3(0.9, 0.45, 1.05).multiplyScalar(size));
    camera.near = size / 100;
    camera.far = size * 100;
    camera.updateProjectionMatrix();
    controls.target.copy(centre);
    controls.update();
  }

  function showTime() {
    const d = action ? action.getClip().duration : 0;
    slider.max = String(d);
    slider.value = String(state.time);
    clock.textContent = state.time.toFixed(2) + ' / ' + d.toFixed(2) + ' s';
    play.textContent = state.playing ? 'pause' : 'play';
  }

  function pickMotion(j) {
    if (!mixer || !clips.length) return;
    j = Math.max(0, Math.min(clips.length - 1, j | 0));
    mixer.stopAllAction();
    action = mixer.clipAction(clips[j]);
    action.play();
    state.motion = j;
    motionSelect.value = String(j);
    frame(motionBox());
    setTime(state.time);
  }

  function setTime(t) {
    if (!action) return;
    const d = action.getClip().duration;
    state.time = d > 0 ? ((t % d) + d) % d : 0;
    if ('t' in params && !state.playing) state.time = Math.min(Math.max(t, 0), d);
    action.time = state.time;
    mixer.update(0);
    showTime();
  }

  function pickModel(i) {
    i = Math.max(0, Math.min(models.length - 1, i | 0));
    state.ready = false;
    root.dataset.state = 'loading';
    loader.load(models[i].url, (gltf) => {
      if (current) scene.remove(current);
      current = gltf.scene;
      current.traverse((o) => { if (o.isSkinnedMesh || o.isMesh) o.frustumCulled = false; });
      scene.add(current);
      mixer = new THREE.AnimationMixer(current);
      clips = gltf.animations;
      motionSelect.innerHTML = '';
      clips.forEach((c, j) => option(motionSelect, j, c.name || ('motion ' + j)));
      state.model = i;
      modelSelect.value = String(i);
      pickMotion(state.motion >= 0 ? state.motion : Number(params.motion || 0));
      if ('t' in params) setTime(Number(params.t));
      state.ready = true;
      state.motions = clips.map((c) => c.name);
      root.dataset.state = 'ready';
    }, undefined, (err) => {
      state.error = 'cannot load ' + models[i].url + ': ' + (err && err.message ? err.message : err);
      root.dataset.state = 'error';
      clock.textContent = state.error;
    });
  }

  modelSelect.addEventListener('change', () => { state.motion = -1; pickModel(Number(modelSelect.value)); });
  motionSelect.addEventListener('change', () => { state.time = 0; pickMotion(Number(motionSelect.value)); });
  play.addEventListener('click', () => { state.playing = !state.playing; showTime(); });
  slider.addEventListener('input', () => { state.playing = false; setTime(Number(slider.value)); });
  window.addEventListener('resize', resize);

  const timer = new THREE.Timer();
  function loop(now) {
    timer.update(now);
    const dt = timer.getDelta();
    if (state.playing && action) setTime(state.time + dt);
    controls.update();
    renderer.render(scene, camera);
    requestAnimationFrame(loop);
  }
  resize();
  if (models.length) pickModel(Number(params.model || 0));
  requestAnimationFrame(loop);
  return state;
}
