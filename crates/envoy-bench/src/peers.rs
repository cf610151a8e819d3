//! The ray tracers compared: every Envoy builder, and Embree at each build quality (with the
//! `embree` feature).

use anyhow::{Result, bail};
use envoy::{BuildOptions, Builder, Hit, Layout, Ray, RayStats, TriangleBvh, TriangleMesh};
#[cfg(feature = "embree")]
use rayon::prelude::*;

#[cfg(feature = "embree")]
use crate::embree;

/// Rays per rayon task when a peer's batch query is a loop of single-ray calls (Envoy's own
/// batch functions use the same size).
#[cfg(feature = "embree")]
const RAYS_PER_TASK: usize = 256;

/// One peer: a library and its build settings (and, for Embree, the tracing API).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Peer {
    /// Envoy's `TriangleBvh` with this builder and node layout.
    Envoy(Builder, Layout),
    /// Embree with this build quality, traced with `rtcIntersect1` / `rtcOccluded1`
    /// (`packets = false`) or 16-wide packets (`rtcIntersect16` / `rtcOccluded16`).
    #[cfg(feature = "embree")]
    Embree {
        /// Build quality.
        quality: embree::Quality,
        /// Trace 16-ray packets instead of single rays.
        packets: bool,
        /// `RTC_SCENE_FLAG_ROBUST`: Embree's watertight (slower) mode.
        robust: bool,
    },
}

impl Peer {
    /// The name in reports and on the command line: `envoy-sah`, `embree-medium`,
    /// `embree-high-p16`, …
    pub fn name(self) -> String {
        match self {
            // The default (fastest) layout goes unnamed: `envoy-binned`, `envoy-sah-bvh2`.
            Peer::Envoy(b, l) if l == Layout::default() => format!("envoy-{}", b.name()),
            Peer::Envoy(b, l) => format!("envoy-{}-{}", b.name(), l.name()),
            #[cfg(feature = "embree")]
            Peer::Embree {
                quality,
                packets,
                robust,
            } => {
                format!(
                    "embree-{}{}{}",
                    quality.name(),
                    if robust { "-robust" } else { "" },
                    if packets { "-p16" } else { "" }
                )
            }
        }
    }

    /// True for the Embree peers.
    pub fn is_embree(self) -> bool {
        !matches!(self, Peer::Envoy(..))
    }

    /// The peers run when none are named: every Envoy builder in the default layout, the
    /// default builder in the binary layout, then Embree LOW, MEDIUM and HIGH with single-ray
    /// queries.
    pub fn defaults() -> Vec<Peer> {
        let mut v: Vec<Peer> = Builder::ALL
            .iter()
            .map(|&b| Peer::Envoy(b, Layout::default()))
            .collect();
        v.push(Peer::Envoy(Builder::best(), Layout::Bvh2));
        #[cfg(feature = "embree")]
        v.extend(embree::Quality::ALL.map(|quality| Peer::Embree {
            quality,
            packets: false,
            robust: false,
        }));
        v
    }

    /// Every peer this binary can run (the defaults plus the packet and robust variants).
    pub fn available() -> Vec<Peer> {
        let mut v = Self::defaults();
        for &b in Builder::ALL {
            for &l in Layout::ALL {
                if !v.contains(&Peer::Envoy(b, l)) {
                    v.push(Peer::Envoy(b, l));
                }
            }
        }
        #[cfg(feature = "embree")]
        for (robust, packets) in [(false, true), (true, false), (true, true)] {
            v.extend(embree::Quality::ALL.map(|quality| Peer::Embree {
                quality,
                packets,
                robust,
            }));
        }
        v
    }

    /// The reference the others are checked against: Embree MEDIUM (its default quality)
    /// when Embree is compiled in, else Envoy's reference SAH builder.
    pub fn reference() -> Peer {
        #[cfg(feature = "embree")]
        return Peer::Embree {
            quality: embree::Quality::Medium,
            packets: false,
            robust: false,
        };
        #[cfg(not(feature = "embree"))]
        Peer::Envoy(Builder::Sah, Layout::Bvh2)
    }

    /// Parses a comma-separated list of peer names (`all` for every available one).
    pub fn parse_list(s: &str) -> Result<Vec<Peer>> {
        let available = Self::available();
        let mut out = Vec::new();
        for name in s.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            if name == "all" {
                out.extend(available.iter().copied());
                continue;
            }
            match available.iter().find(|p| p.name() == name) {
                Some(&p) => out.push(p),
                None => {
                    let names: Vec<String> = available.iter().map(|p| p.name()).collect();
                    let hint = if name.starts_with("embree") && cfg!(not(feature = "embree")) {
                        " (this binary was built without the `embree` feature)"
                    } else {
                        ""
                    };
                    bail!(
                        "unknown peer '{name}'{hint}; available: {}",
                        names.join(", ")
                    );
                }
            }
        }
        let mut seen = std::collections::HashSet::new();
        out.retain(|p| seen.insert(*p));
        if out.is_empty() {
            bail!("no peers named");
        }
        Ok(out)
    }
}

/// What a peer needs from the mesh, prepared once per mesh outside every timing.
pub struct Prepared<'m> {
    /// The mesh itself.
    pub mesh: &'m TriangleMesh<'static>,
    /// Embree's padded shared copy of the arrays.
    #[cfg(feature = "embree")]
    pub shared: Option<embree::SharedMesh>,
}

impl<'m> Prepared<'m> {
    /// Prepares `mesh` for the peers in `peers`.
    pub fn new(mesh: &'m TriangleMesh<'static>, peers: &[Peer]) -> Self {
        let _ = peers;
        Self {
            mesh,
            #[cfg(feature = "embree")]
            shared: peers
                .iter()
                .any(|p| p.is_embree())
                .then(|| embree::SharedMesh::new(mesh)),
        }
    }
}

/// Per-thread-count resources: the rayon pool and (with Embree) the device.
pub struct Context {
    /// The rayon pool of exactly `threads` threads: Envoy builds and traces in it, and Embree's
    /// single-ray or packet calls are spread over it.
    pub pool: rayon::ThreadPool,
    /// Embree's device, configured for the same number of build threads.
    #[cfg(feature = "embree")]
    pub device: Option<embree::Device>,
}

impl Context {
    /// A context for `threads` threads; makes an Embree device if any peer needs one
    /// (`embree_config` is appended to its configuration string).
    pub fn new(threads: usize, peers: &[Peer], embree_config: &str) -> Result<Self> {
        let _ = (peers, embree_config);
        Ok(Self {
            pool: rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()?,
            #[cfg(feature = "embree")]
            device: if peers.iter().any(|p| p.is_embree()) {
                Some(embree::Device::new(threads, embree_config)?)
            } else {
                None
            },
        })
    }
}

/// A peer's acceleration structure, ready for queries.
pub enum Built<'a> {
    /// Envoy's BVH.
    Envoy(Box<TriangleBvh>),
    /// An Embree scene; `packets` selects the 16-wide query API.
    #[cfg(feature = "embree")]
    Embree {
        /// The scene.
        scene: embree::Scene<'a>,
        /// Trace 16-ray packets.
        packets: bool,
    },
    /// Uninhabited: uses the lifetime when Embree is compiled out.
    #[cfg(not(feature = "embree"))]
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<&'a ()>),
}

impl<'a> Built<'a> {
    /// Builds `peer`'s structure over the prepared mesh (the timed step).
    pub fn build(peer: Peer, prep: &'a Prepared<'_>, ctx: &'a Context) -> Result<Self> {
        match peer {
            Peer::Envoy(b, layout) => {
                let options = BuildOptions {
                    layout,
                    ..BuildOptions::with_builder(b)
                };
                Ok(Built::Envoy(Box::new(
                    ctx.pool.install(|| TriangleBvh::build(prep.mesh, &options)),
                )))
            }
            #[cfg(feature = "embree")]
            Peer::Embree {
                quality,
                packets,
                robust,
            } => {
                let device = ctx
                    .device
                    .as_ref()
                    .expect("an Embree device for Embree peers");
                let shared = prep
                    .shared
                    .as_ref()
                    .expect("the shared mesh for Embree peers");
                Ok(Built::Embree {
                    scene: embree::Scene::build(device, shared, quality, robust)?,
                    packets,
                })
            }
        }
    }

    /// Closest hits of `rays` into `hits`, on `pool`.
    pub fn intersect(&self, pool: &rayon::ThreadPool, rays: &[Ray], hits: &mut [Hit]) {
        match self {
            Built::Envoy(bvh) => pool.install(|| bvh.intersect_batch(rays, hits)),
            #[cfg(feature = "embree")]
            Built::Embree { scene, packets } => pool.install(|| {
                rays.par_chunks(RAYS_PER_TASK)
                    .zip(hits.par_chunks_mut(RAYS_PER_TASK))
                    .for_each(|(rays, hits)| {
                        if *packets {
                            for (r, h) in rays.chunks(16).zip(hits.chunks_mut(16)) {
                                scene.intersect16(r, h);
                            }
                        } else {
                            for (r, h) in rays.iter().zip(hits) {
                                *h = scene.intersect(r);
                            }
                        }
                    })
            }),
            #[cfg(not(feature = "embree"))]
            Built::Never(n, _) => match *n {},
        }
    }

    /// Any-hit (occlusion) queries of `rays` into `hits`, on `pool`.
    pub fn occluded(&self, pool: &rayon::ThreadPool, rays: &[Ray], hits: &mut [Hit]) {
        match self {
            Built::Envoy(bvh) => pool.install(|| bvh.intersect_any_batch(rays, hits)),
            #[cfg(feature = "embree")]
            Built::Embree { scene, packets } => pool.install(|| {
                rays.par_chunks(RAYS_PER_TASK)
                    .zip(hits.par_chunks_mut(RAYS_PER_TASK))
                    .for_each(|(rays, hits)| {
                        if *packets {
                            for (r, h) in rays.chunks(16).zip(hits.chunks_mut(16)) {
                                scene.occluded16(r, h);
                            }
                        } else {
                            for (r, h) in rays.iter().zip(hits) {
                                *h = scene.occluded(r);
                            }
                        }
                    })
            }),
            #[cfg(not(feature = "embree"))]
            Built::Never(n, _) => match *n {},
        }
    }

    /// Work per query (Envoy only): closest-hit and any-hit counters over `rays`.
    pub fn counters(&self, pool: &rayon::ThreadPool, rays: &[Ray]) -> Option<(RayStats, RayStats)> {
        match self {
            Built::Envoy(bvh) => {
                let mut scratch = vec![Hit::MISS; rays.len()];
                Some(pool.install(|| {
                    (
                        bvh.intersect_batch_counted(rays, &mut scratch),
                        bvh.intersect_any_batch_counted(rays, &mut scratch),
                    )
                }))
            }
            _ => None,
        }
    }

    /// SAH cost with Envoy's constants (Envoy only; Embree's tree is not visible).
    pub fn sah_cost(&self) -> Option<f64> {
        match self {
            Built::Envoy(bvh) => Some(bvh.stats().sah_cost),
            _ => None,
        }
    }

    /// Bytes the structure holds: Envoy's node, index and leaf-ordered triangle arrays;
    /// Embree's net allocation for the scene (nodes and its own triangle copy).
    pub fn memory_bytes(&self) -> Option<usize> {
        match self {
            Built::Envoy(bvh) => Some(bvh.stats().memory_bytes),
            #[cfg(feature = "embree")]
            Built::Embree { scene, .. } => Some(scene.memory_bytes()),
            #[cfg(not(feature = "embree"))]
            Built::Never(n, _) => match *n {},
        }
    }
}
