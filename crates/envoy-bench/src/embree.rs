//! Intel Embree 3 as a benchmark peer: a thin FFI of our own (no bindings crate) and a small
//! safe wrapper. Everything `unsafe` in the benchmark lives in this module.
//!
//! Layouts follow `/usr/include/embree3/*.h` of Embree 3.13 with `RTC_MAX_INSTANCE_LEVEL_COUNT
//! = 1` and `RTC_MIN_WIDTH = 0` (the Debian build); compile-time assertions below pin them.

use envoy::{Hit, Ray, TriangleMesh};
use std::ffi::{CStr, CString, c_char, c_void};
use std::sync::atomic::{AtomicIsize, Ordering};

/// The raw C API: types, constants and the functions the benchmark calls.
#[allow(non_camel_case_types, non_snake_case, dead_code, missing_docs)]
mod ffi {
    use std::ffi::{c_char, c_int, c_uint, c_void};

    pub type RTCDevice = *mut c_void;
    pub type RTCScene = *mut c_void;
    pub type RTCGeometry = *mut c_void;

    pub const RTC_INVALID_GEOMETRY_ID: c_uint = c_uint::MAX;

    // enum RTCGeometryType
    pub const RTC_GEOMETRY_TYPE_TRIANGLE: c_uint = 0;
    // enum RTCBufferType
    pub const RTC_BUFFER_TYPE_INDEX: c_uint = 0;
    pub const RTC_BUFFER_TYPE_VERTEX: c_uint = 1;
    // enum RTCFormat
    pub const RTC_FORMAT_UINT3: c_uint = 0x5003;
    pub const RTC_FORMAT_FLOAT3: c_uint = 0x9003;
    // enum RTCBuildQuality
    pub const RTC_BUILD_QUALITY_LOW: c_uint = 0;
    pub const RTC_BUILD_QUALITY_MEDIUM: c_uint = 1;
    pub const RTC_BUILD_QUALITY_HIGH: c_uint = 2;
    // enum RTCSceneFlags
    pub const RTC_SCENE_FLAG_ROBUST: c_uint = 1 << 2;
    // enum RTCIntersectContextFlags
    pub const RTC_INTERSECT_CONTEXT_FLAG_INCOHERENT: c_uint = 0;
    pub const RTC_INTERSECT_CONTEXT_FLAG_COHERENT: c_uint = 1;
    // enum RTCDeviceProperty
    pub const RTC_DEVICE_PROPERTY_VERSION: c_uint = 0;
    pub const RTC_DEVICE_PROPERTY_NATIVE_RAY16_SUPPORTED: c_uint = 34;
    pub const RTC_DEVICE_PROPERTY_RAY_MASK_SUPPORTED: c_uint = 64;
    pub const RTC_DEVICE_PROPERTY_BACKFACE_CULLING_ENABLED: c_uint = 65;
    pub const RTC_DEVICE_PROPERTY_TASKING_SYSTEM: c_uint = 128;
    // enum RTCError
    pub const RTC_ERROR_NONE: c_int = 0;

    /// `struct RTC_ALIGN(16) RTCRay`.
    #[repr(C, align(16))]
    #[derive(Clone, Copy, Debug, Default)]
    pub struct RTCRay {
        pub org_x: f32,
        pub org_y: f32,
        pub org_z: f32,
        pub tnear: f32,
        pub dir_x: f32,
        pub dir_y: f32,
        pub dir_z: f32,
        pub time: f32,
        pub tfar: f32,
        pub mask: c_uint,
        pub id: c_uint,
        pub flags: c_uint,
    }

    /// `struct RTC_ALIGN(16) RTCHit`.
    #[repr(C, align(16))]
    #[derive(Clone, Copy, Debug, Default)]
    pub struct RTCHit {
        pub Ng_x: f32,
        pub Ng_y: f32,
        pub Ng_z: f32,
        pub u: f32,
        pub v: f32,
        pub primID: c_uint,
        pub geomID: c_uint,
        pub instID: [c_uint; 1],
    }

    /// `struct RTCRayHit`.
    #[repr(C)]
    #[derive(Clone, Copy, Debug, Default)]
    pub struct RTCRayHit {
        pub ray: RTCRay,
        pub hit: RTCHit,
    }

    /// `struct RTC_ALIGN(32) RTCRay8` (`N = 8`) and `RTC_ALIGN(64) RTCRay16` (`N = 16`):
    /// structure of arrays. Aligned to 64 for both (stricter than Embree asks for N = 8; the
    /// size, a multiple of 64 either way, is unchanged).
    #[repr(C, align(64))]
    #[derive(Clone, Copy, Debug)]
    pub struct RTCRayN<const N: usize> {
        pub org_x: [f32; N],
        pub org_y: [f32; N],
        pub org_z: [f32; N],
        pub tnear: [f32; N],
        pub dir_x: [f32; N],
        pub dir_y: [f32; N],
        pub dir_z: [f32; N],
        pub time: [f32; N],
        pub tfar: [f32; N],
        pub mask: [c_uint; N],
        pub id: [c_uint; N],
        pub flags: [c_uint; N],
    }

    /// `struct RTCHit8` / `RTCHit16`.
    #[repr(C, align(64))]
    #[derive(Clone, Copy, Debug)]
    pub struct RTCHitN<const N: usize> {
        pub Ng_x: [f32; N],
        pub Ng_y: [f32; N],
        pub Ng_z: [f32; N],
        pub u: [f32; N],
        pub v: [f32; N],
        pub primID: [c_uint; N],
        pub geomID: [c_uint; N],
        pub instID: [[c_uint; N]; 1],
    }

    /// `struct RTCRayHit8` / `RTCRayHit16`.
    #[repr(C)]
    #[derive(Clone, Copy, Debug)]
    pub struct RTCRayHitN<const N: usize> {
        pub ray: RTCRayN<N>,
        pub hit: RTCHitN<N>,
    }

    /// The `valid` mask of the 8- and 16-wide calls: -1 for an active lane, 0 for an inactive
    /// one. Embree loads it as one vector, so it must be aligned like the packet.
    #[repr(C, align(64))]
    #[derive(Clone, Copy, Debug)]
    pub struct ValidN<const N: usize>(pub [c_int; N]);

    /// `struct RTCIntersectContext` (no `instStackSize`, no `minWidthDistanceFactor`: the
    /// build has one instance level and no minimum width).
    #[repr(C)]
    #[derive(Clone, Copy, Debug)]
    pub struct RTCIntersectContext {
        pub flags: c_uint,
        pub filter: Option<unsafe extern "C" fn(args: *const c_void)>,
        pub instID: [c_uint; 1],
    }

    /// `RTCErrorFunction`.
    pub type RTCErrorFunction =
        Option<unsafe extern "C" fn(user: *mut c_void, code: c_int, msg: *const c_char)>;
    /// `RTCMemoryMonitorFunction` (`ssize_t bytes`).
    pub type RTCMemoryMonitorFunction =
        Option<unsafe extern "C" fn(user: *mut c_void, bytes: isize, post: bool) -> bool>;

    // Compile-time checks of the layouts against the C headers.
    const _: () = {
        use std::mem::{align_of, offset_of, size_of};
        assert!(size_of::<RTCRay>() == 48 && align_of::<RTCRay>() == 16);
        assert!(offset_of!(RTCRay, tfar) == 32 && offset_of!(RTCRay, flags) == 44);
        assert!(size_of::<RTCHit>() == 32 && align_of::<RTCHit>() == 16);
        assert!(offset_of!(RTCHit, primID) == 20 && offset_of!(RTCHit, instID) == 28);
        assert!(size_of::<RTCRayHit>() == 80 && offset_of!(RTCRayHit, hit) == 48);
        assert!(size_of::<RTCRayN<16>>() == 768 && align_of::<RTCRayN<16>>() == 64);
        assert!(size_of::<RTCHitN<16>>() == 512 && offset_of!(RTCRayHitN<16>, hit) == 768);
        assert!(size_of::<RTCRayN<8>>() == 384 && offset_of!(RTCRayN<8>, tfar) == 256);
        assert!(size_of::<RTCHitN<8>>() == 256 && offset_of!(RTCRayHitN<8>, hit) == 384);
        assert!(offset_of!(RTCHitN<8>, primID) == 160 && offset_of!(RTCHitN<8>, instID) == 224);
        assert!(size_of::<RTCIntersectContext>() == 24);
        assert!(size_of::<ValidN<16>>() == 64 && align_of::<ValidN<16>>() == 64);
        assert!(offset_of!(RTCIntersectContext, filter) == 8);
        assert!(offset_of!(RTCIntersectContext, instID) == 16);
    };

    // Linked by build.rs (`-l embree3`) when the `embree` feature is on.
    unsafe extern "C" {
        pub fn rtcNewDevice(config: *const c_char) -> RTCDevice;
        pub fn rtcReleaseDevice(device: RTCDevice);
        pub fn rtcGetDeviceError(device: RTCDevice) -> c_int;
        pub fn rtcGetDeviceProperty(device: RTCDevice, prop: c_uint) -> isize;
        pub fn rtcSetDeviceErrorFunction(device: RTCDevice, f: RTCErrorFunction, user: *mut c_void);
        pub fn rtcSetDeviceMemoryMonitorFunction(
            device: RTCDevice,
            f: RTCMemoryMonitorFunction,
            user: *mut c_void,
        );

        pub fn rtcNewScene(device: RTCDevice) -> RTCScene;
        pub fn rtcSetSceneBuildQuality(scene: RTCScene, quality: c_uint);
        pub fn rtcSetSceneFlags(scene: RTCScene, flags: c_uint);
        pub fn rtcAttachGeometry(scene: RTCScene, geometry: RTCGeometry) -> c_uint;
        pub fn rtcCommitScene(scene: RTCScene);
        pub fn rtcReleaseScene(scene: RTCScene);

        pub fn rtcNewGeometry(device: RTCDevice, kind: c_uint) -> RTCGeometry;
        pub fn rtcSetGeometryBuildQuality(geometry: RTCGeometry, quality: c_uint);
        pub fn rtcSetSharedGeometryBuffer(
            geometry: RTCGeometry,
            kind: c_uint,
            slot: c_uint,
            format: c_uint,
            ptr: *const c_void,
            byte_offset: usize,
            byte_stride: usize,
            item_count: usize,
        );
        pub fn rtcCommitGeometry(geometry: RTCGeometry);
        pub fn rtcReleaseGeometry(geometry: RTCGeometry);

        pub fn rtcIntersect1(
            scene: RTCScene,
            context: *mut RTCIntersectContext,
            rayhit: *mut RTCRayHit,
        );
        pub fn rtcOccluded1(scene: RTCScene, context: *mut RTCIntersectContext, ray: *mut RTCRay);
        pub fn rtcIntersect8(
            valid: *const ValidN<8>,
            scene: RTCScene,
            context: *mut RTCIntersectContext,
            rayhit: *mut RTCRayHitN<8>,
        );
        pub fn rtcOccluded8(
            valid: *const ValidN<8>,
            scene: RTCScene,
            context: *mut RTCIntersectContext,
            ray: *mut RTCRayN<8>,
        );
        pub fn rtcIntersect16(
            valid: *const ValidN<16>,
            scene: RTCScene,
            context: *mut RTCIntersectContext,
            rayhit: *mut RTCRayHitN<16>,
        );
        pub fn rtcOccluded16(
            valid: *const ValidN<16>,
            scene: RTCScene,
            context: *mut RTCIntersectContext,
            ray: *mut RTCRayN<16>,
        );
    }

    /// `rtcInitIntersectContext`, an inline function in `rtcore_common.h`.
    pub fn init_intersect_context(flags: c_uint) -> RTCIntersectContext {
        RTCIntersectContext {
            flags,
            filter: None,
            instID: [RTC_INVALID_GEOMETRY_ID],
        }
    }
}

/// The width of Embree's ray-packet calls (`rtcIntersect8`/`rtcOccluded8`,
/// `rtcIntersect16`/`rtcOccluded16`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Packet {
    /// 8 rays a call.
    X8,
    /// 16 rays a call.
    X16,
}

impl Packet {
    /// Rays per packet.
    pub const fn lanes(self) -> usize {
        match self {
            Packet::X8 => 8,
            Packet::X16 => 16,
        }
    }
}

/// Embree's BVH build quality.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Quality {
    /// `RTC_BUILD_QUALITY_LOW`: Morton-code (linear) builder.
    Low,
    /// `RTC_BUILD_QUALITY_MEDIUM`: binned SAH, Embree's default.
    Medium,
    /// `RTC_BUILD_QUALITY_HIGH`: binned SAH with spatial splits.
    High,
}

impl Quality {
    /// Every quality, fastest build first.
    pub const ALL: [Quality; 3] = [Quality::Low, Quality::Medium, Quality::High];

    /// Lower-case name (`low`, `medium`, `high`).
    pub const fn name(self) -> &'static str {
        match self {
            Quality::Low => "low",
            Quality::Medium => "medium",
            Quality::High => "high",
        }
    }

    fn raw(self) -> u32 {
        match self {
            Quality::Low => ffi::RTC_BUILD_QUALITY_LOW,
            Quality::Medium => ffi::RTC_BUILD_QUALITY_MEDIUM,
            Quality::High => ffi::RTC_BUILD_QUALITY_HIGH,
        }
    }
}

/// Net bytes Embree holds, kept up to date by the device's memory monitor. Boxed so that its
/// address, handed to Embree, stays put while the [`Device`] moves.
type MemoryCounter = Box<AtomicIsize>;

/// An Embree device configured for a fixed number of build threads.
///
/// Embree's TBB tasking sets a process-wide thread limit from `threads=N`; when two devices
/// live at once the smaller limit wins, so keep only one alive at a time.
pub struct Device {
    raw: ffi::RTCDevice,
    memory: MemoryCounter,
}

/// Prints Embree's error messages (they also surface through `rtcGetDeviceError`).
unsafe extern "C" fn on_error(_user: *mut c_void, code: i32, msg: *const c_char) {
    let text = if msg.is_null() {
        "(no message)".into()
    } else {
        // SAFETY: Embree passes a NUL-terminated message that lives for this call.
        unsafe { CStr::from_ptr(msg) }.to_string_lossy()
    };
    eprintln!("envoy-bench: embree error {code}: {text}");
}

/// Adds each allocation to (and each free from) the device's counter.
unsafe extern "C" fn on_memory(user: *mut c_void, bytes: isize, _post: bool) -> bool {
    // SAFETY: `user` is the `AtomicIsize` boxed in the `Device`, which outlives the device
    // handle (it is released in `Drop` before the box is freed).
    let counter = unsafe { &*(user as *const AtomicIsize) };
    counter.fetch_add(bytes, Ordering::Relaxed);
    true
}

impl Device {
    /// A device that builds with exactly `threads` threads (`threads=N,set_affinity=0`), plus
    /// any `extra` configuration (such as `verbose=1`).
    pub fn new(threads: usize, extra: &str) -> anyhow::Result<Self> {
        let mut config = format!("threads={threads},set_affinity=0");
        if !extra.is_empty() {
            config.push(',');
            config.push_str(extra);
        }
        let c = CString::new(config.clone())?;
        // SAFETY: `c` is a valid NUL-terminated string for the duration of the call.
        let raw = unsafe { ffi::rtcNewDevice(c.as_ptr()) };
        if raw.is_null() {
            // SAFETY: a null device is allowed here and reports the creation error.
            let code = unsafe { ffi::rtcGetDeviceError(std::ptr::null_mut()) };
            anyhow::bail!("rtcNewDevice(\"{config}\") failed (error {code})");
        }
        let memory: MemoryCounter = Box::new(AtomicIsize::new(0));
        let user = &*memory as *const AtomicIsize as *mut c_void;
        // SAFETY: `raw` is a live device; the callbacks are `extern "C"` functions with the
        // signatures the headers declare, and `user` points to the boxed counter that lives as
        // long as the device (see `Drop`).
        unsafe {
            ffi::rtcSetDeviceErrorFunction(raw, Some(on_error), std::ptr::null_mut());
            ffi::rtcSetDeviceMemoryMonitorFunction(raw, Some(on_memory), user);
        }
        Ok(Self { raw, memory })
    }

    /// A description: version, tasking system, native 16-wide packets, ray masks, culling.
    pub fn describe(&self) -> String {
        // SAFETY: `self.raw` is a live device and these are read-only property queries.
        let prop = |p| unsafe { ffi::rtcGetDeviceProperty(self.raw, p) };
        let v = prop(ffi::RTC_DEVICE_PROPERTY_VERSION);
        let tasking = match prop(ffi::RTC_DEVICE_PROPERTY_TASKING_SYSTEM) {
            0 => "internal",
            1 => "TBB",
            2 => "PPL",
            _ => "unknown",
        };
        format!(
            "Embree {}.{}.{} ({tasking} tasking, native 16-wide packets: {}, ray masks: {}, backface culling: {})",
            v / 10000,
            v / 100 % 100,
            v % 100,
            prop(ffi::RTC_DEVICE_PROPERTY_NATIVE_RAY16_SUPPORTED) != 0,
            prop(ffi::RTC_DEVICE_PROPERTY_RAY_MASK_SUPPORTED) != 0,
            prop(ffi::RTC_DEVICE_PROPERTY_BACKFACE_CULLING_ENABLED) != 0,
        )
    }

    /// Net bytes Embree currently holds on this device.
    fn memory_bytes(&self) -> isize {
        self.memory.load(Ordering::SeqCst)
    }

    fn check(&self, what: &str) -> anyhow::Result<()> {
        // SAFETY: `self.raw` is a live device.
        let code = unsafe { ffi::rtcGetDeviceError(self.raw) };
        if code != ffi::RTC_ERROR_NONE {
            anyhow::bail!("{what} failed (embree error {code})");
        }
        Ok(())
    }
}

impl Drop for Device {
    fn drop(&mut self) {
        // SAFETY: `self.raw` is a live device; every scene borrows the device, so none is
        // left. The memory counter is freed only after this call returns.
        unsafe { ffi::rtcReleaseDevice(self.raw) }
    }
}

/// A mesh in the layout Embree shares without copying: `FLOAT3` vertices and `UINT3` indices,
/// each padded with one extra element (Embree reads the last vertex with 16-byte loads).
/// Made once per mesh, outside the timed build.
pub struct SharedMesh {
    positions: Vec<[f32; 3]>,
    indices: Vec<[u32; 3]>,
    triangles: usize,
    vertices: usize,
}

impl SharedMesh {
    /// Copies `mesh` into padded arrays.
    pub fn new(mesh: &TriangleMesh<'_>) -> Self {
        let mut positions = Vec::with_capacity(mesh.vertex_count() + 1);
        positions.extend_from_slice(mesh.positions());
        positions.push([0.0; 3]);
        let mut indices = Vec::with_capacity(mesh.triangle_count() + 1);
        indices.extend_from_slice(mesh.indices());
        indices.push([0; 3]);
        Self {
            positions,
            indices,
            triangles: mesh.triangle_count(),
            vertices: mesh.vertex_count(),
        }
    }
}

/// A committed Embree scene holding one triangle geometry.
pub struct Scene<'a> {
    raw: ffi::RTCScene,
    memory_bytes: usize,
    _device: &'a Device,
    _mesh: &'a SharedMesh,
}

// SAFETY: a committed scene is immutable; Embree allows concurrent queries on it from any
// number of threads. Nothing else is done through `&Scene`.
unsafe impl Sync for Scene<'_> {}

impl<'a> Scene<'a> {
    /// Builds a scene over `mesh` with `quality` (scene and geometry alike: at `LOW` Embree
    /// builds each geometry with its Morton builder, which the geometry's own quality picks);
    /// `robust` sets `RTC_SCENE_FLAG_ROBUST` (watertight intersection, no cracks at edges).
    /// Timing this call times scene creation, the geometry set-up and the BVH build.
    pub fn build(
        device: &'a Device,
        mesh: &'a SharedMesh,
        quality: Quality,
        robust: bool,
    ) -> anyhow::Result<Self> {
        let before = device.memory_bytes();
        // SAFETY: `device.raw` is live. The shared buffers point into `mesh`, which the scene
        // borrows for its whole life, are 4-byte aligned, hold `triangles`/`vertices` items of
        // 12 bytes plus one padding item, and every index is `< vertices` (checked when the
        // `TriangleMesh` was made). The geometry is released after attaching (the scene keeps
        // its own reference).
        let raw = unsafe {
            let scene = ffi::rtcNewScene(device.raw);
            if scene.is_null() {
                anyhow::bail!("rtcNewScene failed");
            }
            ffi::rtcSetSceneBuildQuality(scene, quality.raw());
            if robust {
                ffi::rtcSetSceneFlags(scene, ffi::RTC_SCENE_FLAG_ROBUST);
            }
            let geom = ffi::rtcNewGeometry(device.raw, ffi::RTC_GEOMETRY_TYPE_TRIANGLE);
            if geom.is_null() {
                ffi::rtcReleaseScene(scene);
                anyhow::bail!("rtcNewGeometry failed");
            }
            ffi::rtcSetGeometryBuildQuality(geom, quality.raw());
            ffi::rtcSetSharedGeometryBuffer(
                geom,
                ffi::RTC_BUFFER_TYPE_VERTEX,
                0,
                ffi::RTC_FORMAT_FLOAT3,
                mesh.positions.as_ptr().cast(),
                0,
                12,
                mesh.vertices,
            );
            ffi::rtcSetSharedGeometryBuffer(
                geom,
                ffi::RTC_BUFFER_TYPE_INDEX,
                0,
                ffi::RTC_FORMAT_UINT3,
                mesh.indices.as_ptr().cast(),
                0,
                12,
                mesh.triangles,
            );
            ffi::rtcCommitGeometry(geom);
            ffi::rtcAttachGeometry(scene, geom);
            ffi::rtcReleaseGeometry(geom);
            ffi::rtcCommitScene(scene);
            scene
        };
        let scene = Self {
            raw,
            memory_bytes: (device.memory_bytes() - before).max(0) as usize,
            _device: device,
            _mesh: mesh,
        };
        device.check("building the Embree scene")?;
        Ok(scene)
    }

    /// Bytes Embree allocated for the scene and still holds after the commit (BVH nodes and
    /// its own triangle copy; the shared vertex and index arrays are not counted).
    pub fn memory_bytes(&self) -> usize {
        self.memory_bytes
    }

    /// The closest hit along `ray` (`rtcIntersect1`), or [`Hit::MISS`].
    #[inline]
    pub fn intersect(&self, ray: &Ray) -> Hit {
        if !ray.is_valid() {
            return Hit::MISS;
        }
        let mut ctx = ffi::init_intersect_context(ffi::RTC_INTERSECT_CONTEXT_FLAG_INCOHERENT);
        let mut rh = ffi::RTCRayHit {
            ray: to_rtc(ray),
            hit: ffi::RTCHit {
                primID: ffi::RTC_INVALID_GEOMETRY_ID,
                geomID: ffi::RTC_INVALID_GEOMETRY_ID,
                instID: [ffi::RTC_INVALID_GEOMETRY_ID],
                ..Default::default()
            },
        };
        // SAFETY: the scene is committed; `ctx` and `rh` are valid, properly aligned and
        // initialised as the API requires (geomID invalid, mask all ones).
        unsafe { ffi::rtcIntersect1(self.raw, &mut ctx, &mut rh) };
        if rh.hit.geomID == ffi::RTC_INVALID_GEOMETRY_ID {
            Hit::MISS
        } else {
            Hit {
                t: rh.ray.tfar,
                prim: rh.hit.primID,
                u: rh.hit.u,
                v: rh.hit.v,
            }
        }
    }

    /// Whether anything lies along `ray` (`rtcOccluded1`). Embree reports no hit details, so a
    /// hit is returned as `t = NaN`, `prim = 0`.
    #[inline]
    pub fn occluded(&self, ray: &Ray) -> Hit {
        if !ray.is_valid() {
            return Hit::MISS;
        }
        let mut ctx = ffi::init_intersect_context(ffi::RTC_INTERSECT_CONTEXT_FLAG_INCOHERENT);
        let mut r = to_rtc(ray);
        // SAFETY: the scene is committed; `ctx` and `r` are valid and aligned.
        unsafe { ffi::rtcOccluded1(self.raw, &mut ctx, &mut r) };
        occluded_hit(r.tfar)
    }

    /// Closest hits of up to `N` rays as one packet: `rtcIntersect8` (`N = 8`) or
    /// `rtcIntersect16` (`N = 16`).
    pub fn intersect_packet<const N: usize>(&self, rays: &[Ray], hits: &mut [Hit]) {
        assert!(rays.len() <= N && rays.len() == hits.len());
        let (valid, ray) = to_rtc_packet::<N>(rays);
        let mut rh = ffi::RTCRayHitN {
            ray,
            hit: ffi::RTCHitN {
                Ng_x: [0.0; N],
                Ng_y: [0.0; N],
                Ng_z: [0.0; N],
                u: [0.0; N],
                v: [0.0; N],
                primID: [ffi::RTC_INVALID_GEOMETRY_ID; N],
                geomID: [ffi::RTC_INVALID_GEOMETRY_ID; N],
                instID: [[ffi::RTC_INVALID_GEOMETRY_ID; N]],
            },
        };
        let mut ctx = ffi::init_intersect_context(ffi::RTC_INTERSECT_CONTEXT_FLAG_COHERENT);
        // SAFETY: the scene is committed; `valid` (N lanes, -1 active, 0 inactive) and `rh` are
        // aligned as Embree requires (64 bytes), and `rh` is initialised for every lane. The
        // casts only restate `N` (the match arm's width) as the literal the prototype names.
        unsafe {
            match N {
                8 => ffi::rtcIntersect8(
                    (&raw const valid).cast(),
                    self.raw,
                    &mut ctx,
                    (&raw mut rh).cast(),
                ),
                16 => ffi::rtcIntersect16(
                    (&raw const valid).cast(),
                    self.raw,
                    &mut ctx,
                    (&raw mut rh).cast(),
                ),
                _ => panic!("Embree has no {N}-ray packet call"),
            }
        }
        for (i, h) in hits.iter_mut().enumerate() {
            *h = if valid.0[i] == 0 || rh.hit.geomID[i] == ffi::RTC_INVALID_GEOMETRY_ID {
                Hit::MISS
            } else {
                Hit {
                    t: rh.ray.tfar[i],
                    prim: rh.hit.primID[i],
                    u: rh.hit.u[i],
                    v: rh.hit.v[i],
                }
            };
        }
    }

    /// Occlusion of up to `N` rays as one packet: `rtcOccluded8` or `rtcOccluded16`.
    pub fn occluded_packet<const N: usize>(&self, rays: &[Ray], hits: &mut [Hit]) {
        assert!(rays.len() <= N && rays.len() == hits.len());
        let (valid, mut ray) = to_rtc_packet::<N>(rays);
        let mut ctx = ffi::init_intersect_context(ffi::RTC_INTERSECT_CONTEXT_FLAG_COHERENT);
        // SAFETY: as in `intersect_packet`.
        unsafe {
            match N {
                8 => ffi::rtcOccluded8(
                    (&raw const valid).cast(),
                    self.raw,
                    &mut ctx,
                    (&raw mut ray).cast(),
                ),
                16 => ffi::rtcOccluded16(
                    (&raw const valid).cast(),
                    self.raw,
                    &mut ctx,
                    (&raw mut ray).cast(),
                ),
                _ => panic!("Embree has no {N}-ray packet call"),
            }
        }
        for (i, h) in hits.iter_mut().enumerate() {
            *h = if valid.0[i] == 0 {
                Hit::MISS
            } else {
                occluded_hit(ray.tfar[i])
            };
        }
    }
}

impl Drop for Scene<'_> {
    fn drop(&mut self) {
        // SAFETY: `self.raw` is a live scene and no query is running (they borrow `self`).
        unsafe { ffi::rtcReleaseScene(self.raw) }
    }
}

/// Embree marks an occluded ray by setting `tfar` to `-inf`.
#[inline]
fn occluded_hit(tfar: f32) -> Hit {
    if tfar == f32::NEG_INFINITY {
        Hit {
            t: f32::NAN,
            prim: 0,
            u: 0.0,
            v: 0.0,
        }
    } else {
        Hit::MISS
    }
}

#[inline]
fn to_rtc(r: &Ray) -> ffi::RTCRay {
    ffi::RTCRay {
        org_x: r.origin.x,
        org_y: r.origin.y,
        org_z: r.origin.z,
        tnear: r.tmin,
        dir_x: r.dir.x,
        dir_y: r.dir.y,
        dir_z: r.dir.z,
        time: 0.0,
        tfar: r.tmax,
        mask: u32::MAX,
        id: 0,
        flags: 0,
    }
}

fn to_rtc_packet<const N: usize>(rays: &[Ray]) -> (ffi::ValidN<N>, ffi::RTCRayN<N>) {
    let mut valid = ffi::ValidN([0; N]);
    let mut p = ffi::RTCRayN {
        org_x: [0.0; N],
        org_y: [0.0; N],
        org_z: [0.0; N],
        tnear: [0.0; N],
        dir_x: [0.0; N],
        dir_y: [0.0; N],
        dir_z: [1.0; N],
        time: [0.0; N],
        tfar: [f32::NEG_INFINITY; N],
        mask: [u32::MAX; N],
        id: [0; N],
        flags: [0; N],
    };
    for (i, r) in rays.iter().enumerate() {
        if !r.is_valid() {
            continue;
        }
        valid.0[i] = -1;
        p.org_x[i] = r.origin.x;
        p.org_y[i] = r.origin.y;
        p.org_z[i] = r.origin.z;
        p.tnear[i] = r.tmin;
        p.dir_x[i] = r.dir.x;
        p.dir_y[i] = r.dir.y;
        p.dir_z[i] = r.dir.z;
        p.tfar[i] = r.tmax;
        p.id[i] = i as u32;
    }
    (valid, p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use envoy::Vec3;

    #[test]
    fn one_triangle_round_trip() {
        let mesh = TriangleMesh::new(
            vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            vec![[0, 1, 2]],
        )
        .unwrap();
        let device = Device::new(1, "").unwrap();
        let shared = SharedMesh::new(&mesh);
        for q in Quality::ALL {
            for robust in [false, true] {
                let scene = Scene::build(&device, &shared, q, robust).unwrap();
                let hit = Ray::new(Vec3::new(0.25, 0.25, -2.0), Vec3::new(0.0, 0.0, 2.0));
                let miss = Ray::new(Vec3::new(0.75, 0.75, -2.0), Vec3::new(0.0, 0.0, 2.0));
                let h = scene.intersect(&hit);
                // t is in units of the (unnormalised) direction, as in Envoy. Embree's own
                // arithmetic is not exact: LOW quality gave 0.99999994 on a Zen 1 EPYC.
                assert_eq!(h.prim, 0);
                assert!(
                    (h.t - 1.0).abs() < 1e-6,
                    "{q:?} robust={robust}: t = {}",
                    h.t
                );
                assert!((h.u - 0.25).abs() < 1e-6 && (h.v - 0.25).abs() < 1e-6);
                assert!(!scene.intersect(&miss).is_hit());
                assert!(scene.occluded(&hit).is_hit() && !scene.occluded(&miss).is_hit());
                let short = Ray::segment(hit.origin, hit.dir, 0.0, 0.5);
                assert!(!scene.occluded(&short).is_hit());
                let rays = [hit, miss, short];
                for width in [Packet::X8, Packet::X16] {
                    let mut hits = [Hit::MISS; 3];
                    match width {
                        Packet::X8 => scene.intersect_packet::<8>(&rays, &mut hits),
                        Packet::X16 => scene.intersect_packet::<16>(&rays, &mut hits),
                    }
                    assert_eq!(hits.map(|h| h.is_hit()), [true, false, false]);
                    assert!((hits[0].t - 1.0).abs() < 1e-6, "t = {}", hits[0].t);
                    match width {
                        Packet::X8 => scene.occluded_packet::<8>(&rays, &mut hits),
                        Packet::X16 => scene.occluded_packet::<16>(&rays, &mut hits),
                    }
                    assert_eq!(hits.map(|h| h.is_hit()), [true, false, false]);
                }
                assert!(scene.memory_bytes() > 0);
            }
        }
    }
}
