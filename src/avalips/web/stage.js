// The 3-D stage both viewers share (viewer.js with the server, standalone.js without one): the
// renderer, lights, camera and orbit controls in a page element, the avatar shown with its
// face framed, and the render loop. three comes through the page's import map.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

export function createStage(stage) {
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio);
  stage.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x1d2126);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 1.6));
  const key = new THREE.DirectionalLight(0xffffff, 2.2);
  key.position.set(0.6, 1, 2);
  scene.add(key);
  const camera = new THREE.PerspectiveCamera(30, 1, 0.01, 1000);
  const controls = new OrbitControls(camera, renderer.domElement);
  const resize = () => {
    const w = stage.clientWidth, h = stage.clientHeight;
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(1, h);
    camera.updateProjectionMatrix();
  };
  new ResizeObserver(resize).observe(stage);
  resize();
  return { renderer, scene, camera, controls };
}

// A glTF (its URL, or a .glb's bytes) on the stage in place of `previous`, the camera on its
// face; its scene and the meshes that carry morph targets.
export async function showAvatar({ scene, camera, controls }, source, previous) {
  const loader = new GLTFLoader();
  const gltf = await (source instanceof ArrayBuffer ? loader.parseAsync(source, "") : loader.loadAsync(source));
  if (previous) scene.remove(previous);
  scene.add(gltf.scene);
  const morphed = [];
  gltf.scene.traverse((o) => o.isMesh && o.morphTargetDictionary && morphed.push(o));
  lookAt(camera, controls, morphed.length ? morphed : [gltf.scene]);
  return { root: gltf.scene, morphed };
}

// Paint every animation frame, `step()` first (the weights and the panel for this paint).
export function renderLoop({ renderer, scene, camera, controls }, step) {
  const tick = () => {
    step();
    controls.update();
    renderer.render(scene, camera);
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}

// Look at the face: the box of the meshes that carry morph targets, from the front (+z).
function lookAt(camera, controls, objects) {
  const box = new THREE.Box3();
  for (const o of objects) box.expandByObject(o);
  const size = box.getSize(new THREE.Vector3());
  const center = box.getCenter(new THREE.Vector3());
  const extent = Math.max(size.x, size.y) || 1;
  const dist = (extent / 2 / Math.tan(THREE.MathUtils.degToRad(camera.fov / 2))) * 1.25;
  camera.position.set(center.x, center.y, center.z + size.z / 2 + dist);
  camera.near = dist / 100;
  camera.far = dist * 100;
  camera.updateProjectionMatrix();
  controls.target.copy(center);
  controls.update();
}
