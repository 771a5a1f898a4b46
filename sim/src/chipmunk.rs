//! A minimal safe binding to Chipmunk2D 7.0.3: the calls pymunk makes for
//! gym-pusht's scene, and nothing else.
//!
//! This is the crate's only `unsafe` code. The safety argument is local: a
//! [`Space`] owns its `cpSpace` and every body and shape it created, hands out
//! only indices into them, and frees them all (shapes, then bodies, then the
//! space) when dropped. Chipmunk keeps no global state between spaces apart
//! from the one-time debug banner, so a space may move between threads.
//!
//! Debian's build of the library has its debug assertions on: a non-finite
//! position or velocity aborts the process. The wrapper therefore refuses
//! non-finite input itself ([`ChipmunkError`]) before it reaches the library.

#![allow(
    unsafe_code,
    reason = "the FFI boundary to Chipmunk2D; see the module docs for the safety argument"
)]

use std::os::raw::{c_double, c_int};
use std::sync::Once;

/// Chipmunk's `cpVect`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vect {
    pub x: f64,
    pub y: f64,
}

impl Vect {
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Transform {
    a: c_double,
    b: c_double,
    c: c_double,
    d: c_double,
    tx: c_double,
    ty: c_double,
}

#[repr(C)]
struct CpSpace {
    _private: [u8; 0],
}
#[repr(C)]
struct CpBody {
    _private: [u8; 0],
}
#[repr(C)]
struct CpShape {
    _private: [u8; 0],
}

#[link(name = "chipmunk")]
unsafe extern "C" {
    fn cpSpaceNew() -> *mut CpSpace;
    fn cpSpaceFree(space: *mut CpSpace);
    fn cpSpaceSetGravity(space: *mut CpSpace, gravity: Vect);
    fn cpSpaceSetDamping(space: *mut CpSpace, damping: c_double);
    fn cpSpaceAddBody(space: *mut CpSpace, body: *mut CpBody) -> *mut CpBody;
    fn cpSpaceAddShape(space: *mut CpSpace, shape: *mut CpShape) -> *mut CpShape;
    fn cpSpaceRemoveBody(space: *mut CpSpace, body: *mut CpBody);
    fn cpSpaceRemoveShape(space: *mut CpSpace, shape: *mut CpShape);
    fn cpSpaceStep(space: *mut CpSpace, dt: c_double);

    fn cpBodyNew(mass: c_double, moment: c_double) -> *mut CpBody;
    fn cpBodyNewKinematic() -> *mut CpBody;
    fn cpBodyNewStatic() -> *mut CpBody;
    fn cpBodyFree(body: *mut CpBody);
    fn cpBodyGetPosition(body: *const CpBody) -> Vect;
    fn cpBodySetPosition(body: *mut CpBody, pos: Vect);
    fn cpBodySetCenterOfGravity(body: *mut CpBody, cog: Vect);
    fn cpBodyGetVelocity(body: *const CpBody) -> Vect;
    fn cpBodySetVelocity(body: *mut CpBody, velocity: Vect);
    fn cpBodyGetAngle(body: *const CpBody) -> c_double;
    fn cpBodySetAngle(body: *mut CpBody, angle: c_double);
    fn cpBodyLocalToWorld(body: *const CpBody, point: Vect) -> Vect;

    fn cpSegmentShapeNew(body: *mut CpBody, a: Vect, b: Vect, radius: c_double) -> *mut CpShape;
    fn cpCircleShapeNew(body: *mut CpBody, radius: c_double, offset: Vect) -> *mut CpShape;
    fn cpPolyShapeNew(
        body: *mut CpBody,
        count: c_int,
        verts: *const Vect,
        transform: Transform,
        radius: c_double,
    ) -> *mut CpShape;
    fn cpPolyShapeGetCount(shape: *const CpShape) -> c_int;
    fn cpPolyShapeGetVert(shape: *const CpShape, index: c_int) -> Vect;
    fn cpShapeGetCenterOfGravity(shape: *mut CpShape) -> Vect;
    fn cpShapeFree(shape: *mut CpShape);

    fn cpMomentForPoly(
        m: c_double,
        count: c_int,
        verts: *const Vect,
        offset: Vect,
        radius: c_double,
    ) -> c_double;
    fn cpMomentForBox(m: c_double, width: c_double, height: c_double) -> c_double;
}

unsafe extern "C" {
    fn dup(fd: c_int) -> c_int;
    fn dup2(old: c_int, new: c_int) -> c_int;
    fn close(fd: c_int) -> c_int;
    fn fflush(stream: *mut std::ffi::c_void) -> c_int;
}

/// Input Chipmunk's assertions would abort on.
#[derive(Debug, Clone, PartialEq)]
pub enum ChipmunkError {
    NonFinite { what: &'static str, value: f64 },
    TooManyVertices(usize),
}

impl std::fmt::Display for ChipmunkError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NonFinite { what, value } => write!(f, "{what} is not finite ({value})"),
            Self::TooManyVertices(n) => write!(f, "a polygon of {n} vertices is too large"),
        }
    }
}

impl std::error::Error for ChipmunkError {}

fn finite(what: &'static str, values: &[f64]) -> Result<(), ChipmunkError> {
    match values.iter().find(|v| !v.is_finite()) {
        Some(&value) => Err(ChipmunkError::NonFinite { what, value }),
        None => Ok(()),
    }
}

/// Chipmunk's `cpMomentForPoly` (offset 0).
pub fn moment_for_poly(mass: f64, verts: &[Vect], radius: f64) -> Result<f64, ChipmunkError> {
    let count =
        c_int::try_from(verts.len()).map_err(|_| ChipmunkError::TooManyVertices(verts.len()))?;
    finite(
        "a polygon vertex",
        &verts.iter().flat_map(|v| [v.x, v.y]).collect::<Vec<_>>(),
    )?;
    // SAFETY: `verts` is a live slice of `count` cpVect values; the call only reads it.
    Ok(unsafe { cpMomentForPoly(mass, count, verts.as_ptr(), Vect::new(0.0, 0.0), radius) })
}

/// Index of a body in its [`Space`] (or of a free body).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BodyId(usize);

/// Index of a shape in its [`Space`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShapeId(usize);

/// What kind of body to make.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BodyKind {
    Dynamic { mass: f64, moment: f64 },
    Kinematic,
    Static,
}

/// A Chipmunk space with the bodies and shapes it owns.
pub struct Space {
    space: *mut CpSpace,
    /// Every body this space created, and whether it was added to the space.
    bodies: Vec<(*mut CpBody, bool)>,
    /// Every shape this space created, and whether it was added to the space.
    shapes: Vec<(*mut CpShape, bool)>,
}

// SAFETY: a Space exclusively owns its cpSpace and every body and shape in it;
// Chipmunk keeps no state shared between spaces (the shape id counter is per
// space), so moving the whole set to another thread is sound. It is not Sync.
unsafe impl Send for Space {}

static BANNER: Once = Once::new();

impl Space {
    /// `cpSpaceNew`. The first space of the process is made with stdout
    /// pointed at /dev/null: Debian's debug build prints a banner there once,
    /// which would corrupt JSON on stdout.
    pub fn new() -> Self {
        let mut space = std::ptr::null_mut();
        BANNER.call_once(|| {
            let devnull = std::fs::OpenOptions::new().write(true).open("/dev/null");
            // SAFETY: plain POSIX fd calls on fds this function owns; stdout is
            // restored before returning, and fflush(NULL) flushes every C stream.
            unsafe {
                let saved = dup(1);
                if let (Ok(null), true) = (&devnull, saved >= 0) {
                    use std::os::fd::AsRawFd;
                    dup2(null.as_raw_fd(), 1);
                    space = cpSpaceNew();
                    fflush(std::ptr::null_mut());
                    dup2(saved, 1);
                }
                if saved >= 0 {
                    close(saved);
                }
            }
        });
        if space.is_null() {
            // SAFETY: cpSpaceNew has no preconditions.
            space = unsafe { cpSpaceNew() };
        }
        Self {
            space,
            bodies: Vec::new(),
            shapes: Vec::new(),
        }
    }

    pub fn set_gravity(&mut self, gravity: Vect) -> Result<(), ChipmunkError> {
        finite("gravity", &[gravity.x, gravity.y])?;
        // SAFETY: self.space is a live space owned by self.
        unsafe { cpSpaceSetGravity(self.space, gravity) };
        Ok(())
    }

    pub fn set_damping(&mut self, damping: f64) -> Result<(), ChipmunkError> {
        finite("damping", &[damping])?;
        // SAFETY: as above.
        unsafe { cpSpaceSetDamping(self.space, damping) };
        Ok(())
    }

    /// Creates a body; it joins the simulation only after [`Space::add_body`].
    pub fn new_body(&mut self, kind: BodyKind) -> Result<BodyId, ChipmunkError> {
        // SAFETY: the constructors have no preconditions beyond finite numbers.
        let body = match kind {
            BodyKind::Dynamic { mass, moment } => {
                finite("body mass and moment", &[mass, moment])?;
                unsafe { cpBodyNew(mass, moment) }
            }
            BodyKind::Kinematic => unsafe { cpBodyNewKinematic() },
            BodyKind::Static => unsafe { cpBodyNewStatic() },
        };
        self.bodies.push((body, false));
        Ok(BodyId(self.bodies.len() - 1))
    }

    pub fn add_body(&mut self, id: BodyId) {
        let (body, added) = &mut self.bodies[id.0];
        if !*added {
            // SAFETY: both pointers are live and owned by self; a body is added once.
            unsafe { cpSpaceAddBody(self.space, *body) };
            *added = true;
        }
    }

    fn push_shape(&mut self, shape: *mut CpShape) -> ShapeId {
        self.shapes.push((shape, false));
        ShapeId(self.shapes.len() - 1)
    }

    /// Adds a shape to the simulation (its body must have been added first,
    /// as Chipmunk requires; pymunk's `space.add(body, shapes...)` does so).
    pub fn add_shape(&mut self, id: ShapeId) {
        let (shape, added) = &mut self.shapes[id.0];
        if !*added {
            // SAFETY: both pointers are live and owned by self; a shape is added once.
            unsafe { cpSpaceAddShape(self.space, *shape) };
            *added = true;
        }
    }

    /// `cpSegmentShapeNew` on `body` (not yet added).
    pub fn new_segment(
        &mut self,
        body: BodyId,
        a: Vect,
        b: Vect,
        radius: f64,
    ) -> Result<ShapeId, ChipmunkError> {
        finite("segment", &[a.x, a.y, b.x, b.y, radius])?;
        let body = self.bodies[body.0].0;
        // SAFETY: body is live and owned by self.
        let shape = unsafe { cpSegmentShapeNew(body, a, b, radius) };
        Ok(self.push_shape(shape))
    }

    /// `cpCircleShapeNew` (offset 0) on `body` (not yet added).
    pub fn new_circle(&mut self, body: BodyId, radius: f64) -> Result<ShapeId, ChipmunkError> {
        finite("circle radius", &[radius])?;
        let body = self.bodies[body.0].0;
        // SAFETY: body is live and owned by self.
        let shape = unsafe { cpCircleShapeNew(body, radius, Vect::new(0.0, 0.0)) };
        Ok(self.push_shape(shape))
    }

    /// `cpPolyShapeNew` with the identity transform (not yet added).
    /// Chipmunk stores the convex hull of `verts`, re-ordered.
    pub fn new_poly(
        &mut self,
        body: BodyId,
        verts: &[Vect],
        radius: f64,
    ) -> Result<ShapeId, ChipmunkError> {
        let count = c_int::try_from(verts.len())
            .map_err(|_| ChipmunkError::TooManyVertices(verts.len()))?;
        finite(
            "a polygon vertex",
            &verts.iter().flat_map(|v| [v.x, v.y]).collect::<Vec<_>>(),
        )?;
        let body = self.bodies[body.0].0;
        let identity = Transform {
            a: 1.0,
            b: 0.0,
            c: 0.0,
            d: 1.0,
            tx: 0.0,
            ty: 0.0,
        };
        // SAFETY: body is live; verts is a live slice of `count` values, only read.
        let shape = unsafe { cpPolyShapeNew(body, count, verts.as_ptr(), identity, radius) };
        Ok(self.push_shape(shape))
    }

    /// The stored (hull-ordered) vertices of a polygon shape, in body coordinates.
    pub fn poly_vertices(&self, shape: ShapeId) -> Vec<Vect> {
        let shape = self.shapes[shape.0].0;
        // SAFETY: shape is a live polygon shape owned by self (new_poly made it).
        unsafe {
            let n = cpPolyShapeGetCount(shape);
            (0..n).map(|i| cpPolyShapeGetVert(shape, i)).collect()
        }
    }

    pub fn shape_center_of_gravity(&self, shape: ShapeId) -> Vect {
        // SAFETY: shape is live and owned by self.
        unsafe { cpShapeGetCenterOfGravity(self.shapes[shape.0].0) }
    }

    pub fn step(&mut self, dt: f64) -> Result<(), ChipmunkError> {
        finite("time step", &[dt])?;
        // SAFETY: self.space is live; every body and shape in it is owned by self.
        unsafe { cpSpaceStep(self.space, dt) };
        Ok(())
    }

    fn body(&self, id: BodyId) -> *mut CpBody {
        self.bodies[id.0].0
    }

    pub fn position(&self, id: BodyId) -> Vect {
        // SAFETY: the body is live and owned by self.
        unsafe { cpBodyGetPosition(self.body(id)) }
    }

    pub fn set_position(&mut self, id: BodyId, p: Vect) -> Result<(), ChipmunkError> {
        finite("a body position", &[p.x, p.y])?;
        // SAFETY: as above.
        unsafe { cpBodySetPosition(self.body(id), p) };
        Ok(())
    }

    pub fn velocity(&self, id: BodyId) -> Vect {
        // SAFETY: as above.
        unsafe { cpBodyGetVelocity(self.body(id)) }
    }

    pub fn set_velocity(&mut self, id: BodyId, v: Vect) -> Result<(), ChipmunkError> {
        finite("a body velocity", &[v.x, v.y])?;
        // SAFETY: as above.
        unsafe { cpBodySetVelocity(self.body(id), v) };
        Ok(())
    }

    pub fn angle(&self, id: BodyId) -> f64 {
        // SAFETY: as above.
        unsafe { cpBodyGetAngle(self.body(id)) }
    }

    pub fn set_angle(&mut self, id: BodyId, angle: f64) -> Result<(), ChipmunkError> {
        finite("a body angle", &[angle])?;
        // SAFETY: as above.
        unsafe { cpBodySetAngle(self.body(id), angle) };
        Ok(())
    }

    pub fn set_center_of_gravity(&mut self, id: BodyId, cog: Vect) -> Result<(), ChipmunkError> {
        finite("a centre of gravity", &[cog.x, cog.y])?;
        // SAFETY: as above.
        unsafe { cpBodySetCenterOfGravity(self.body(id), cog) };
        Ok(())
    }

    /// `cpBodyLocalToWorld`: the body's transform applied to a local point.
    pub fn local_to_world(&self, id: BodyId, point: Vect) -> Vect {
        // SAFETY: as above.
        unsafe { cpBodyLocalToWorld(self.body(id), point) }
    }
}

impl Default for Space {
    fn default() -> Self {
        Self::new()
    }
}

/// Chipmunk's `cpMomentForBox`.
pub fn moment_for_box(mass: f64, width: f64, height: f64) -> f64 {
    // SAFETY: pure arithmetic.
    unsafe { cpMomentForBox(mass, width, height) }
}

impl Drop for Space {
    fn drop(&mut self) {
        // SAFETY: every pointer was created by this space and is freed once:
        // shapes leave the space and are freed, then bodies, then the space.
        unsafe {
            for &(shape, added) in &self.shapes {
                if added {
                    cpSpaceRemoveShape(self.space, shape);
                }
                cpShapeFree(shape);
            }
            for &(body, added) in &self.bodies {
                if added {
                    cpSpaceRemoveBody(self.space, body);
                }
                cpBodyFree(body);
            }
            cpSpaceFree(self.space);
        }
    }
}
