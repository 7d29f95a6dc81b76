//! A stand-in for comedilib: the C calls the plant looks up (`comedi_open`, ...,
//! `comedi_strerror`), answered by the plant's scripted board ([`FakeDaq`]). The "device"
//! passed to `comedi_open` is a TOML file holding the board's [`Script`]
//! (`trms_plant::rig::fake::Script`: input codes, failing calls, a log of every write), so a
//! system test runs the real plant binary and `trms rig` through `dlopen` against a board
//! that fails when the test says. Never installed; built only for the tests.

use std::collections::HashMap;
use std::ffi::{c_char, c_int, c_uint, CStr};
use std::sync::atomic::{AtomicI32, Ordering};
use trms_plant::rig::daq::{ChannelAt, Daq, DaqError};
use trms_plant::rig::fake::FakeDaq;
use trms_plant::rig::scale::Unit;

/// comedilib's `comedi_range`.
#[repr(C)]
pub struct CRange {
    min: f64,
    max: f64,
    unit: c_uint,
}

/// What `comedi_open` returns.
pub struct Board {
    daq: FakeDaq,
    /// `comedi_get_range` hands out pointers that stay valid until close.
    ranges: HashMap<(u32, u32, u32), Box<CRange>>,
}

static ERRNO: AtomicI32 = AtomicI32::new(0);

fn failed(e: DaqError) -> c_int {
    ERRNO.store(e.errno, Ordering::Relaxed);
    -1
}

fn count(r: Result<u32, DaqError>) -> c_int {
    r.map_or_else(failed, |n| n as c_int)
}

/// # Safety
/// `path` is a NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn comedi_open(path: *const c_char) -> *mut Board {
    let p = CStr::from_ptr(path).to_string_lossy().into_owned();
    if !std::path::Path::new(&p).exists() {
        ERRNO.store(2, Ordering::Relaxed);
        return std::ptr::null_mut();
    }
    match FakeDaq::from_file(&p) {
        Some(daq) => Box::into_raw(Box::new(Board {
            daq,
            ranges: HashMap::new(),
        })),
        None => {
            ERRNO.store(22, Ordering::Relaxed);
            std::ptr::null_mut()
        }
    }
}

/// # Safety
/// `b` came from [`comedi_open`] and is not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn comedi_close(b: *mut Board) -> c_int {
    drop(Box::from_raw(b));
    0
}

/// # Safety
/// `b` came from [`comedi_open`].
#[no_mangle]
pub unsafe extern "C" fn comedi_get_n_subdevices(b: *mut Board) -> c_int {
    count((*b).daq.n_subdevices())
}

/// # Safety
/// `b` came from [`comedi_open`].
#[no_mangle]
pub unsafe extern "C" fn comedi_get_subdevice_type(b: *mut Board, s: c_uint) -> c_int {
    (*b).daq.subdevice_type(s).map_or_else(failed, |t| t.code())
}

/// # Safety
/// `b` came from [`comedi_open`].
#[no_mangle]
pub unsafe extern "C" fn comedi_get_n_channels(b: *mut Board, s: c_uint) -> c_int {
    count((*b).daq.n_channels(s))
}

/// # Safety
/// `b` came from [`comedi_open`].
#[no_mangle]
pub unsafe extern "C" fn comedi_get_maxdata(b: *mut Board, s: c_uint, c: c_uint) -> c_uint {
    (*b).daq.maxdata(s, c).unwrap_or_else(|e| {
        failed(e);
        0
    })
}

/// # Safety
/// `b` came from [`comedi_open`].
#[no_mangle]
pub unsafe extern "C" fn comedi_get_n_ranges(b: *mut Board, s: c_uint, c: c_uint) -> c_int {
    count((*b).daq.n_ranges(s, c))
}

/// # Safety
/// `b` came from [`comedi_open`].
#[no_mangle]
pub unsafe extern "C" fn comedi_get_range(
    b: *mut Board,
    s: c_uint,
    c: c_uint,
    r: c_uint,
) -> *const CRange {
    let b = &mut *b;
    match b.daq.range(s, c, r) {
        Ok(x) => {
            let unit = match x.unit {
                Unit::Volt => 0,
                Unit::MilliAmp => 1,
                Unit::None => 2,
                Unit::Other(u) => u,
            };
            let e = b.ranges.entry((s, c, r)).or_insert_with(|| {
                Box::new(CRange {
                    min: x.min,
                    max: x.max,
                    unit,
                })
            });
            &**e
        }
        Err(e) => {
            failed(e);
            std::ptr::null()
        }
    }
}

fn at(subdevice: c_uint, channel: c_uint, range: c_uint, aref: c_uint) -> ChannelAt {
    ChannelAt {
        subdevice,
        channel,
        range,
        aref,
    }
}

/// # Safety
/// `b` came from [`comedi_open`]; `data` points to a writable `unsigned int`.
#[no_mangle]
pub unsafe extern "C" fn comedi_data_read(
    b: *mut Board,
    s: c_uint,
    c: c_uint,
    r: c_uint,
    aref: c_uint,
    data: *mut c_uint,
) -> c_int {
    match (*b).daq.read(at(s, c, r, aref)) {
        Ok(v) => {
            *data = v;
            1
        }
        Err(e) => failed(e),
    }
}

/// # Safety
/// `b` came from [`comedi_open`].
#[no_mangle]
pub unsafe extern "C" fn comedi_data_write(
    b: *mut Board,
    s: c_uint,
    c: c_uint,
    r: c_uint,
    aref: c_uint,
    data: c_uint,
) -> c_int {
    match (*b).daq.write(at(s, c, r, aref), data) {
        Ok(()) => 1,
        Err(e) => failed(e),
    }
}

#[no_mangle]
pub extern "C" fn comedi_errno() -> c_int {
    ERRNO.load(Ordering::Relaxed)
}

#[no_mangle]
pub extern "C" fn comedi_strerror(errno: c_int) -> *const c_char {
    let s: &'static CStr = match errno {
        2 => c"No such file or directory",
        5 => c"Input/output error",
        22 => c"Invalid argument",
        _ => c"Unknown error",
    };
    s.as_ptr()
}
