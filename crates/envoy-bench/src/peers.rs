//! The ray tracers compared: every Envoy builder, Embree at each build quality (feature
//! `embree`), and the Rust BVH crates `obvhs`, `bvh` and `parry3d` (features `obvhs`,
//! `bvh-crate`, `parry`; see [`crate::rust_peers`]).
//!
//! Adding a peer: a [`Peer`] variant (with its name in [`Peer::name`] and its place in
//! [`Peer::defaults`] / [`Peer::available`]), and a structure built in [`Built::build`]. A
//! peer traced one ray at a time implements [`RayPeer`] and is built as [`Built::Rust`]: the
//! batch loops, counters and agreement then come for free.

use crate::report::Work;
#[allow(unused_imports)]
use crate::rust_peers::{self, RayPeer};
use anyhow::{Result, bail};
use envoy::{
    BuildOptions, Builder, ClusterSize, Hit, Layout, Partition, Ray, TriangleBvh, TriangleMesh,
};

#[cfg(feature = "embree")]
use crate::embree;

/// One peer: a library and its build settings (and, for Embree, the tracing API).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Peer {
    /// Envoy's `TriangleBvh` with this builder and node layout.
    Envoy(Builder, Layout),
    /// Envoy's `TriangleBvh` with this builder in the default (BVH8) layout, traced as packets
    /// of consecutive rays (`intersect_packets` / `intersect_any_packets`: 16 rays a packet
    /// with AVX-512, 8 with AVX2).
    EnvoyPackets(Builder),
    /// Envoy's `TriangleBvh` with this builder, then reinsertion with its default settings
    /// (`BuildOptions::optimize`), in the default layout: `envoy-<builder>-ri`.
    EnvoyReinsert(Builder),
    /// Envoy's `TriangleBvh` over clusters: this builder over clusters made by this
    /// partition, of at most this size (always BVH8).
    EnvoyClustered(Builder, Partition, ClusterSize),
    /// Embree with this build quality, traced with `rtcIntersect1` / `rtcOccluded1`
    /// (`packets = None`) or 8- or 16-wide packets (`rtcIntersect8` / `rtcOccluded8`,
    /// `rtcIntersect16` / `rtcOccluded16`).
    #[cfg(feature = "embree")]
    Embree {
        /// Build quality.
        quality: embree::Quality,
        /// Trace ray packets of this width instead of single rays.
        packets: Option<embree::Packet>,
        /// `RTC_SCENE_FLAG_ROBUST`: Embree's watertight (slower) mode.
        robust: bool,
    },
    /// The `obvhs` crate: a PLOC build preset, traversed as BVH2 or CWBVH.
    #[cfg(feature = "obvhs")]
    Obvhs {
        /// Tree layout traversed.
        layout: rust_peers::obvhs::Layout,
        /// The crate's build preset.
        preset: rust_peers::obvhs::Preset,
    },
    /// The `bvh` crate (svenstaro): binned SAH, one triangle a leaf.
    #[cfg(feature = "bvh-crate")]
    BvhCrate,
    /// `parry3d`'s BVH with this build strategy.
    #[cfg(feature = "parry")]
    Parry(rust_peers::parry::Strategy),
}

impl Peer {
    /// The name in reports and on the command line: `envoy-sah`, `embree-medium`,
    /// `embree-high-p16`, …
    pub fn name(self) -> String {
        match self {
            // The default (fastest) layout goes unnamed: `envoy-binned`, `envoy-sah-bvh2`.
            Peer::Envoy(b, l) if l == Layout::default() => format!("envoy-{}", b.name()),
            Peer::Envoy(b, l) => format!("envoy-{}-{}", b.name(), l.name()),
            Peer::EnvoyPackets(b) => format!("envoy-{}-p16", b.name()),
            Peer::EnvoyReinsert(b) => format!("envoy-{}-ri", b.name()),
            // `envoy-lbvh-morton64`, `envoy-sah-metis-page`.
            Peer::EnvoyClustered(b, p, ClusterSize::Page) => {
                format!("envoy-{}-{}-page", b.name(), p.name())
            }
            Peer::EnvoyClustered(b, p, k) => format!("envoy-{}-{}{k}", b.name(), p.name()),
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
                    packets.map_or(String::new(), |p| format!("-p{}", p.lanes()))
                )
            }
            #[cfg(feature = "obvhs")]
            Peer::Obvhs { layout, preset } => {
                format!("obvhs-{}-{}", layout.name(), preset.name())
            }
            #[cfg(feature = "bvh-crate")]
            Peer::BvhCrate => "bvh-sah".to_string(),
            #[cfg(feature = "parry")]
            Peer::Parry(s) => format!("parry-{}", s.name()),
        }
    }

    /// An Envoy peer's build options (`None` for the other libraries).
    pub fn envoy_options(self) -> Option<BuildOptions> {
        match self {
            Peer::Envoy(b, layout) => Some(BuildOptions {
                layout,
                ..BuildOptions::with_builder(b)
            }),
            Peer::EnvoyClustered(b, partition, cluster_size) => Some(BuildOptions {
                partition,
                cluster_size,
                ..BuildOptions::with_builder(b)
            }),
            Peer::EnvoyPackets(b) => Some(BuildOptions::with_builder(b)),
            Peer::EnvoyReinsert(b) => Some(BuildOptions {
                optimize: Some(envoy::optimize::Reinsertion::default()),
                ..BuildOptions::with_builder(b)
            }),
            #[allow(unreachable_patterns)]
            _ => None,
        }
    }

    /// True for the Embree peers.
    pub fn is_embree(self) -> bool {
        #[cfg(feature = "embree")]
        return matches!(self, Peer::Embree { .. });
        #[cfg(not(feature = "embree"))]
        false
    }

    /// The peers from other Rust crates compiled in, in report order; `all` adds every
    /// obvhs preset.
    // Each crate's block is compiled only with its feature: with one feature the pushes could
    // be a `vec![]`, with none `v` need not be mutable.
    #[allow(clippy::vec_init_then_push)]
    fn rust_crates(all: bool) -> Vec<Peer> {
        let _ = all;
        #[allow(unused_mut)]
        let mut v = Vec::new();
        #[cfg(feature = "obvhs")]
        {
            use rust_peers::obvhs::{Layout, Preset};
            let presets: &[Preset] = if all {
                &Preset::ALL
            } else {
                &[Preset::Fast, Preset::Medium, Preset::Slow]
            };
            for layout in Layout::ALL {
                for &preset in presets {
                    if all || layout == Layout::Cwbvh || preset == Preset::Medium {
                        v.push(Peer::Obvhs { layout, preset });
                    }
                }
            }
        }
        #[cfg(feature = "bvh-crate")]
        v.push(Peer::BvhCrate);
        #[cfg(feature = "parry")]
        v.extend(rust_peers::parry::Strategy::ALL.map(Peer::Parry));
        v
    }

    /// The peers run when none are named: every Envoy builder in the default layout, the
    /// default builder in the binary layout, then Embree LOW, MEDIUM and HIGH with single-ray
    /// queries, then the Rust crates compiled in (obvhs: CWBVH with the
    /// fast, medium and slow presets and BVH2 with medium; bvh; parry binned and PLOC).
    pub fn defaults() -> Vec<Peer> {
        let mut v: Vec<Peer> = Builder::ALL
            .iter()
            .map(|&b| Peer::Envoy(b, Layout::default()))
            .collect();
        v.push(Peer::Envoy(Builder::best(), Layout::Bvh2));
        #[cfg(feature = "embree")]
        v.extend(embree::Quality::ALL.map(|quality| Peer::Embree {
            quality,
            packets: None,
            robust: false,
        }));
        v.extend(Self::rust_crates(false));
        v
    }

    /// Every peer this binary can run (the defaults plus every Envoy builder in every layout
    /// and with reinsertion, the packet and robust variants, and every obvhs preset in both
    /// layouts).
    pub fn available() -> Vec<Peer> {
        let mut v = Self::defaults();
        for &b in Builder::ALL {
            for &l in Layout::ALL {
                if !v.contains(&Peer::Envoy(b, l)) {
                    v.push(Peer::Envoy(b, l));
                }
            }
            v.push(Peer::EnvoyPackets(b));
        }
        v.extend(Builder::ALL.iter().map(|&b| Peer::EnvoyReinsert(b)));
        v.extend(Self::clustered());
        v.extend(Self::rust_crates(true));
        // `rust_crates(true)` repeats the default crate peers; keep the first of each.
        let mut seen = std::collections::HashSet::new();
        v.retain(|p| seen.insert(*p));
        #[cfg(feature = "embree")]
        {
            use embree::Packet::{X8, X16};
            for (robust, packets) in [
                (false, Some(X16)),
                (false, Some(X8)),
                (true, None),
                (true, Some(X16)),
                (true, Some(X8)),
            ] {
                v.extend(embree::Quality::ALL.map(|quality| Peer::Embree {
                    quality,
                    packets,
                    robust,
                }));
            }
        }
        v
    }

    /// The Envoy peers over clusters: every builder with every partition compiled in at the
    /// default size, and the LBVH over Morton clusters at the other sizes.
    pub fn clustered() -> Vec<Peer> {
        let mut v = Vec::new();
        let partitions = [Partition::Bvh, Partition::Morton, Partition::Metis];
        for &b in Builder::ALL {
            for p in partitions.into_iter().filter(|p| p.available()) {
                v.push(Peer::EnvoyClustered(b, p, ClusterSize::default()));
            }
        }
        for k in [
            ClusterSize::Triangles(32),
            ClusterSize::Triangles(128),
            ClusterSize::Page,
        ] {
            v.push(Peer::EnvoyClustered(Builder::Lbvh, Partition::Morton, k));
        }
        v
    }

    /// The reference the others are checked against: Embree MEDIUM (its default quality)
    /// when Embree is compiled in, else Envoy's reference SAH builder.
    pub fn reference() -> Peer {
        #[cfg(feature = "embree")]
        return Peer::Embree {
            quality: embree::Quality::Medium,
            packets: None,
            robust: false,
        };
        #[cfg(not(feature = "embree"))]
        Peer::Envoy(Builder::Sah, Layout::Bvh2)
    }

    /// A clustered Envoy peer of any size: `envoy-<builder>-<partition><K>` (K from 1 to
    /// `envoy::cluster::MAX_CLUSTER_SIZE`) or `envoy-<builder>-<partition>-page`, for a
    /// partition this build has; [`Peer::available`] lists only a few sizes.
    fn parse_clustered(name: &str) -> Option<Peer> {
        let (builder, rest) = name.strip_prefix("envoy-")?.split_once('-')?;
        let builder: Builder = builder.parse().ok()?;
        if rest.parse::<Layout>().is_ok() {
            // `envoy-sah-bvh8` names a layout (the default one, listed as `envoy-sah`), not
            // BVH clusters of 8.
            return None;
        }
        let (partition, size) = match rest.strip_suffix("-page") {
            Some(p) => (p, ClusterSize::Page),
            None => {
                let (p, k) = rest.split_at(rest.find(|c: char| c.is_ascii_digit())?);
                (p, k.parse().ok()?)
            }
        };
        let partition: Partition = partition.parse().ok()?;
        (partition != Partition::None).then_some(Peer::EnvoyClustered(builder, partition, size))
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
            let found = available.iter().copied().find(|p| p.name() == name);
            match found.or_else(|| Self::parse_clustered(name)) {
                Some(p) => out.push(p),
                None => {
                    let names: Vec<String> = available.iter().map(|p| p.name()).collect();
                    let hint = [
                        ("embree", "embree", cfg!(feature = "embree")),
                        ("obvhs", "obvhs", cfg!(feature = "obvhs")),
                        ("bvh-", "bvh-crate", cfg!(feature = "bvh-crate")),
                        ("parry", "parry", cfg!(feature = "parry")),
                    ]
                    .iter()
                    .find(|(prefix, _, on)| name.starts_with(prefix) && !on)
                    .map_or_else(String::new, |(_, feature, _)| {
                        format!(" (this binary was built without the `{feature}` feature)")
                    });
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

/// Report notes on the crate peers among `peers`: crate version, build and query API, and
/// thread control.
pub fn crate_notes(peers: &[Peer]) -> Vec<String> {
    let _ = peers;
    #[allow(unused_mut)]
    let mut notes = Vec::new();
    #[cfg(feature = "obvhs")]
    if peers.iter().any(|p| matches!(p, Peer::Obvhs { .. })) {
        notes.push(
            "obvhs 0.4 (`parallel` feature): `build_bvh2_from_tris` / `build_cwbvh_from_tris` \
             with the named `BvhBuildParams` preset (PLOC + reinsertion; `slow`/`very-slow` \
             add spatial pre-splits), triangles then copied into leaf order (timed); queries \
             `ray_traverse` (closest) and `ray_traverse_miss` (any-hit) with the crate's \
             two-sided Möller–Trumbore `Triangle::intersect`. Builds multi-threaded on the \
             rayon pool. Nodes per ray: n/a (the traversal calls back per triangle only)."
                .to_string(),
        );
    }
    #[cfg(feature = "bvh-crate")]
    if peers.contains(&Peer::BvhCrate) {
        notes.push(
            "bvh 0.13 (svenstaro; default features: rayon, simd): shape array + \
             `Bvh::build_par` (binned SAH, one triangle a leaf; multi-threaded on the rayon \
             pool); closest hit = `nearest_traverse_iterator` (leaves by box entry distance, \
             a heap per ray) stopped at the first box beyond the best hit, any-hit = \
             `traverse_iterator` stopped at the first hit. The crate's triangle test culls \
             back faces, so Envoy's two-sided Möller–Trumbore is used; its rays are unbounded, \
             so `tmax` only limits the triangle hits. Nodes per ray: n/a."
                .to_string(),
        );
    }
    #[cfg(feature = "parry")]
    if peers.iter().any(|p| matches!(p, Peer::Parry(_))) {
        notes.push(
            "parry3d 0.31: `parry-binned` = `TriMesh::new` (copies the arrays; binned SAH \
             `Bvh`) + `CompositeShapeRef::cast_local_ray`; `parry-ploc` = \
             `Bvh::from_leaves(Ploc)` over the triangle boxes + `Bvh::cast_ray` with \
             `Triangle::cast_local_ray` (both best-first with a SIMD box test). Any-hit: \
             `Bvh::traverse` with an early exit (parry has no any-hit ray query). \
             Single-threaded builds (`--threads` only changes tracing). Nodes per ray = box \
             tests (scalar test, same boxes)."
                .to_string(),
        );
    }
    notes
}

/// What a peer needs from the mesh, prepared once per mesh outside every timing.
pub struct Prepared<'m> {
    /// The mesh itself.
    pub mesh: &'m TriangleMesh<'static>,
    /// Embree's padded shared copy of the arrays.
    #[cfg(feature = "embree")]
    pub shared: Option<embree::SharedMesh>,
    /// The mesh as obvhs triangles (its builders read a slice of them).
    #[cfg(feature = "obvhs")]
    pub obvhs: Option<Vec<::obvhs::triangle::Triangle>>,
    /// The mesh in parry's vector types.
    #[cfg(feature = "parry")]
    pub parry: Option<rust_peers::parry::Input>,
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
            #[cfg(feature = "obvhs")]
            obvhs: peers
                .iter()
                .any(|p| matches!(p, Peer::Obvhs { .. }))
                .then(|| rust_peers::obvhs::triangles(mesh)),
            #[cfg(feature = "parry")]
            parry: peers
                .iter()
                .any(|p| matches!(p, Peer::Parry(_)))
                .then(|| rust_peers::parry::Input::new(mesh)),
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
    /// Envoy's BVH, traced as packets.
    EnvoyPackets(Box<TriangleBvh>),
    /// An Embree scene; `packets` selects a packet query API.
    #[cfg(feature = "embree")]
    Embree {
        /// The scene.
        scene: embree::Scene<'a>,
        /// Trace ray packets of this width.
        packets: Option<embree::Packet>,
    },
    /// A peer from another Rust crate, traced one ray at a time (never built when no crate
    /// peer is compiled in).
    #[cfg_attr(
        not(any(feature = "obvhs", feature = "bvh-crate", feature = "parry")),
        allow(dead_code)
    )]
    Rust(Box<dyn RayPeer + 'a>),
}

impl<'a> Built<'a> {
    /// Envoy's BVH with `options` over the prepared mesh, on the peer's pool.
    fn envoy(options: &BuildOptions, prep: &Prepared<'_>, ctx: &Context) -> Self {
        Built::Envoy(Box::new(
            ctx.pool.install(|| TriangleBvh::build(prep.mesh, options)),
        ))
    }

    /// Builds `peer`'s structure over the prepared mesh (the timed step).
    pub fn build(peer: Peer, prep: &'a Prepared<'_>, ctx: &'a Context) -> Result<Self> {
        match peer {
            Peer::Envoy(..) | Peer::EnvoyClustered(..) | Peer::EnvoyReinsert(_) => Ok(
                Built::envoy(&peer.envoy_options().expect("an Envoy peer"), prep, ctx),
            ),
            Peer::EnvoyPackets(_) => {
                let options = peer.envoy_options().expect("an Envoy peer");
                Ok(Built::EnvoyPackets(Box::new(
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
            #[cfg(feature = "obvhs")]
            Peer::Obvhs { layout, preset } => {
                let tris = prep
                    .obvhs
                    .as_ref()
                    .expect("obvhs triangles for obvhs peers");
                Ok(Built::Rust(Box::new(ctx.pool.install(|| {
                    rust_peers::obvhs::Scene::build(prep.mesh, tris, layout, preset)
                }))))
            }
            #[cfg(feature = "bvh-crate")]
            Peer::BvhCrate => {
                Ok(Built::Rust(Box::new(ctx.pool.install(|| {
                    rust_peers::bvh_crate::Scene::build(prep.mesh)
                }))))
            }
            #[cfg(feature = "parry")]
            Peer::Parry(strategy) => {
                let input = prep.parry.as_ref().expect("parry input for parry peers");
                Ok(Built::Rust(Box::new(ctx.pool.install(|| {
                    rust_peers::parry::Scene::build(prep.mesh, input, strategy)
                })?)))
            }
        }
    }

    /// Closest hits of `rays` into `hits`, on `pool`.
    pub fn intersect(&self, pool: &rayon::ThreadPool, rays: &[Ray], hits: &mut [Hit]) {
        match self {
            Built::Envoy(bvh) => pool.install(|| bvh.intersect_batch(rays, hits)),
            Built::EnvoyPackets(bvh) => pool.install(|| bvh.intersect_packets(rays, hits)),
            #[cfg(feature = "embree")]
            Built::Embree { scene, packets } => {
                rust_peers::for_each_chunk(pool, rays, hits, |rays, hits| match packets {
                    None => {
                        for (r, h) in rays.iter().zip(hits) {
                            *h = scene.intersect(r);
                        }
                    }
                    Some(embree::Packet::X8) => {
                        for (r, h) in rays.chunks(8).zip(hits.chunks_mut(8)) {
                            scene.intersect_packet::<8>(r, h);
                        }
                    }
                    Some(embree::Packet::X16) => {
                        for (r, h) in rays.chunks(16).zip(hits.chunks_mut(16)) {
                            scene.intersect_packet::<16>(r, h);
                        }
                    }
                })
            }
            Built::Rust(p) => p.intersect_batch(pool, rays, hits),
        }
    }

    /// Any-hit (occlusion) queries of `rays` into `hits`, on `pool`.
    pub fn occluded(&self, pool: &rayon::ThreadPool, rays: &[Ray], hits: &mut [Hit]) {
        match self {
            Built::Envoy(bvh) => pool.install(|| bvh.intersect_any_batch(rays, hits)),
            Built::EnvoyPackets(bvh) => pool.install(|| bvh.intersect_any_packets(rays, hits)),
            #[cfg(feature = "embree")]
            Built::Embree { scene, packets } => {
                rust_peers::for_each_chunk(pool, rays, hits, |rays, hits| match packets {
                    None => {
                        for (r, h) in rays.iter().zip(hits) {
                            *h = scene.occluded(r);
                        }
                    }
                    Some(embree::Packet::X8) => {
                        for (r, h) in rays.chunks(8).zip(hits.chunks_mut(8)) {
                            scene.occluded_packet::<8>(r, h);
                        }
                    }
                    Some(embree::Packet::X16) => {
                        for (r, h) in rays.chunks(16).zip(hits.chunks_mut(16)) {
                            scene.occluded_packet::<16>(r, h);
                        }
                    }
                })
            }
            Built::Rust(p) => p.occluded_batch(pool, rays, hits),
        }
    }

    /// Work per query, closest-hit and any-hit, over `rays`: Envoy's counters, and what the
    /// other Rust crates let be counted (`None` for Embree, whose traversal is not visible).
    pub fn counters(&self, pool: &rayon::ThreadPool, rays: &[Ray]) -> Option<(Work, Work)> {
        match self {
            Built::Envoy(bvh) => {
                let mut scratch = vec![Hit::MISS; rays.len()];
                Some(pool.install(|| {
                    (
                        Work::from(bvh.intersect_batch_counted(rays, &mut scratch)),
                        Work::from(bvh.intersect_any_batch_counted(rays, &mut scratch)),
                    )
                }))
            }
            Built::EnvoyPackets(bvh) => {
                let mut scratch = vec![Hit::MISS; rays.len()];
                Some(pool.install(|| {
                    (
                        Work::from(bvh.intersect_packets_counted(rays, &mut scratch)),
                        Work::from(bvh.intersect_any_packets_counted(rays, &mut scratch)),
                    )
                }))
            }
            Built::Rust(p) => p.counters(pool, rays),
            #[cfg(feature = "embree")]
            Built::Embree { .. } => None,
        }
    }

    /// SAH cost with Envoy's constants (Envoy only; the other trees are not in Envoy's form).
    pub fn sah_cost(&self) -> Option<f64> {
        match self {
            Built::Envoy(bvh) | Built::EnvoyPackets(bvh) => Some(bvh.stats().sah_cost),
            _ => None,
        }
    }

    /// Bytes of everything the structure keeps: Envoy's [`TriangleBvh::held_bytes`] (the
    /// binary tree and the builder's working buffers besides what queries read); Embree's net
    /// allocation (which is all of it); not known for the other crates.
    pub fn held_bytes(&self) -> Option<usize> {
        match self {
            Built::Envoy(bvh) | Built::EnvoyPackets(bvh) => Some(bvh.held_bytes()),
            #[cfg(feature = "embree")]
            Built::Embree { scene, .. } => Some(scene.memory_bytes()),
            Built::Rust(_) => None,
        }
    }

    /// Bytes the structure holds: Envoy's node, index and leaf-ordered triangle arrays;
    /// Embree's net allocation for the scene (nodes and its own triangle copy); for the other
    /// crates, their node, index and triangle arrays.
    pub fn memory_bytes(&self) -> Option<usize> {
        match self {
            Built::Envoy(bvh) | Built::EnvoyPackets(bvh) => Some(bvh.stats().memory_bytes),
            #[cfg(feature = "embree")]
            Built::Embree { scene, .. } => Some(scene.memory_bytes()),
            Built::Rust(p) => p.memory_bytes(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::{Agreement, same_closest};
    use crate::scene;
    use envoy::Vec3;
    use envoy::rays::RayKind;

    /// Rays of every standard kind plus shadow rays (from Envoy SAH's primary hits), and
    /// Envoy SAH's closest hits for each set.
    fn workload(
        mesh: &TriangleMesh<'static>,
        pool: &rayon::ThreadPool,
    ) -> Vec<(Vec<Ray>, Vec<Hit>)> {
        let bvh = TriangleBvh::build(mesh, &BuildOptions::with_builder(Builder::Sah));
        let mut sets: Vec<Vec<Ray>> = [RayKind::Primary, RayKind::Incoherent, RayKind::Center]
            .iter()
            .map(|&k| scene::standard_rays(k, mesh, 3000, 7))
            .collect();
        let mut primary_hits = vec![Hit::MISS; sets[0].len()];
        pool.install(|| bvh.intersect_batch(&sets[0], &mut primary_hits));
        sets.push(scene::shadow_rays(mesh, &sets[0], &primary_hits));
        sets.into_iter()
            .map(|rays| {
                let mut hits = vec![Hit::MISS; rays.len()];
                pool.install(|| bvh.intersect_batch(&rays, &mut hits));
                (rays, hits)
            })
            .collect()
    }

    /// Every peer this binary has (with all features: Embree and the Rust crates, every
    /// preset) agrees with Envoy SAH on a sphere and a triangle soup: closest-hit hit/miss and
    /// `t` within the report's tolerance, any-hit hit/miss, on at least 99.5% of the rays of
    /// each set, and the same triangle for at least 99% of the rays both hit.
    #[test]
    fn every_peer_agrees_with_envoy() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for (name, mesh) in [
            ("sphere", envoy::procedural::sphere(24, 48)),
            ("soup", scene::triangle_soup(3000, 11)),
        ] {
            let work = workload(&mesh, &pool);
            let peers = Peer::available();
            let prep = Prepared::new(&mesh, &peers);
            let ctx = Context::new(2, &peers, "").unwrap();
            for &peer in &peers {
                let built = Built::build(peer, &prep, &ctx).unwrap();
                for (j, (rays, reference)) in work.iter().enumerate() {
                    let mut closest = vec![Hit::MISS; rays.len()];
                    let mut any = vec![Hit::MISS; rays.len()];
                    built.intersect(&ctx.pool, rays, &mut closest);
                    built.occluded(&ctx.pool, rays, &mut any);
                    let a = Agreement::check(reference, &closest, &any, 0.0);
                    let what = format!("{} on {name}, set {j}", peer.name());
                    assert!(a.rays > 100, "{what}: too few rays");
                    assert!(
                        a.worst_fraction() >= 0.995,
                        "{what}: closest {} / any {} of {} disagree",
                        a.closest,
                        a.any,
                        a.rays
                    );
                    let both: Vec<usize> = (0..rays.len())
                        .filter(|&i| reference[i].is_hit() && closest[i].is_hit())
                        .collect();
                    let same_prim = both
                        .iter()
                        .filter(|&&i| reference[i].prim == closest[i].prim)
                        .count();
                    assert!(
                        same_prim as f64 >= 0.99 * both.len() as f64,
                        "{what}: {same_prim} of {} hits on the same triangle",
                        both.len()
                    );
                    for &i in &both {
                        if reference[i].prim == closest[i].prim
                            && same_closest(&reference[i], &closest[i], 0.0)
                        {
                            // Same triangle, same t: the barycentrics match too.
                            assert!(
                                (reference[i].u - closest[i].u).abs() < 1e-3
                                    && (reference[i].v - closest[i].v).abs() < 1e-3,
                                "{what}: ray {i}: {:?} vs {:?}",
                                reference[i],
                                closest[i]
                            );
                        }
                    }
                }
            }
        }
    }

    /// Invalid rays miss, and an empty or one-triangle mesh builds and answers, for every peer.
    #[test]
    fn peers_handle_odd_input() {
        let tri = TriangleMesh::new(
            vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            vec![[0, 1, 2]],
        )
        .unwrap();
        let empty = TriangleMesh::new(vec![], vec![]).unwrap();
        let hit = Ray::new(Vec3::new(0.25, 0.25, -2.0), Vec3::new(0.0, 0.0, 2.0));
        let back = Ray::new(Vec3::new(0.25, 0.25, 2.0), Vec3::new(0.0, 0.0, -1.0));
        let short = Ray::segment(hit.origin, hit.dir, 0.0, 0.5);
        let late = Ray::segment(hit.origin, hit.dir, 1.5, 10.0);
        let nan = Ray::new(Vec3::new(f32::NAN, 0.0, 0.0), Vec3::new(0.0, 0.0, 1.0));
        let zero = Ray::new(Vec3::ZERO, Vec3::ZERO);
        let rays = [hit, back, short, late, nan, zero];
        let peers = Peer::available();
        for (mesh, expect) in [
            (&tri, [true, true, false, false, false, false]),
            (&empty, [false; 6]),
        ] {
            let prep = Prepared::new(mesh, &peers);
            let ctx = Context::new(1, &peers, "").unwrap();
            for &peer in &peers {
                let built = Built::build(peer, &prep, &ctx).unwrap();
                let mut closest = [Hit::MISS; 6];
                let mut any = [Hit::MISS; 6];
                built.intersect(&ctx.pool, &rays, &mut closest);
                built.occluded(&ctx.pool, &rays, &mut any);
                let name = peer.name();
                assert_eq!(closest.map(|h| h.is_hit()), expect, "{name} closest");
                assert_eq!(any.map(|h| h.is_hit()), expect, "{name} any-hit");
                if expect[0] {
                    // Embree's LOW-quality scene gives t one ulp off on some CPUs (0.99999994
                    // on a Zen 1 EPYC): exact for Envoy, within a few ulps for the peers.
                    assert_eq!(closest[0].prim, 0, "{name}");
                    assert!(
                        (closest[0].t - 1.0).abs() < 1e-6,
                        "{name}: t = {}",
                        closest[0].t
                    );
                    assert!((closest[1].t - 2.0).abs() < 1e-6, "{name}");
                }
                let _ = built.counters(&ctx.pool, &rays);
                let _ = built.memory_bytes();
            }
        }
    }

    #[test]
    fn names_round_trip() {
        for p in Peer::available() {
            assert_eq!(Peer::parse_list(&p.name()).unwrap(), vec![p]);
        }
        assert!(Peer::parse_list("nope").is_err());
        // Clustered peers of any size parse, beyond the sizes listed.
        assert_eq!(
            Peer::parse_list("envoy-lbvh-morton16,envoy-sah-bvh-page").unwrap(),
            vec![
                Peer::EnvoyClustered(Builder::Lbvh, Partition::Morton, ClusterSize::Triangles(16)),
                Peer::EnvoyClustered(Builder::Sah, Partition::Bvh, ClusterSize::Page),
            ]
        );
        for bad in [
            "envoy-lbvh-morton0",
            "envoy-lbvh-none16",
            "envoy-lbvh-morton",
            "envoy-x-bvh16",
            "envoy-sah-bvh8",
        ] {
            assert!(Peer::parse_list(bad).is_err(), "{bad}");
        }
    }
}
